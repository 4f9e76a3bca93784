"""On-disk format of the dataset: self-describing, memory-mappable shards.

A dataset directory holds ``meta.json`` (the generation config, format version, shard list and
counts) and one directory per shard, ``shard_NNNNN/``, written under ``shard_NNNNN.partial/``
and renamed when complete, so a shard that exists is complete. A shard holds plain ``.npy``
arrays (``np.load(..., mmap_mode="r")`` reads them without loading them into RAM), one row per
sample (a 10 Hz tick), and its own ``meta.json`` with counts, episodes and SHA-256 checksums:

    grids.npy      (N, H, ceil(W/8)) uint8  occupancy, bit-packed along W (np.packbits)
    moving.npy     (N, H, ceil(W/8)) uint8  cells whose hits belong to other moving vehicles
                                            (evaluation-only label, never a training input)
    states.npy     (N, 4) float32           ego [x, y, v, phi], world frame
    commands.npy   (N, 2) float32           expert command [v_cmd, delta_cmd]
    t_s.npy        (N,) float32             episode time
    episode.npy    (N,) int32               episode index within the shard
    routes.npy     (P, 2) float32           every episode's reference route, concatenated
    agents.npy     (N, M, 4) float32        privileged: every other vehicle's [x, y, v, phi],
                                            world frame, NaN where an episode has fewer than M
                                            (format 2; read only when a consumer asks for it)

The shard's ``meta.json`` also gives, from format 2, each episode's road outlines (``roads``,
world-frame polygons) and the vehicles' body rectangle (``agent_body``), so that a consumer can
rasterise the full footprints of the other vehicles, occluded ones included: the privileged
bird's-eye view of Learning by Cheating's teacher (``observenet/data/privileged.py``).
ObserveNet never reads them.

Bit-packing makes a 128 x 128 grid 2 KiB instead of 16 KiB; compression (npz) would forbid
memory mapping.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # format 1: the same without the privileged layer
ARRAYS = ("grids", "moving", "states", "commands", "t_s", "episode", "routes", "agents")
PRIVILEGED_ARRAYS = ("agents",)  # opened only by read_shard(privileged=True)
REPAIR_HINT = "run `python -m observenet.data.generate` again with the same config: it resumes and rebuilds only what is broken"


class DatasetError(RuntimeError):
    """A dataset file is missing, truncated, corrupt or of another format version."""


def shard_name(index: int) -> str:
    return f"shard_{index:05d}"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pack_grids(grids: np.ndarray) -> np.ndarray:
    """(N, H, W) {0,1} -> (N, H, ceil(W/8)) uint8."""
    return np.packbits(grids.astype(bool), axis=-1)


def unpack_grids(packed: np.ndarray, width: int) -> np.ndarray:
    """(..., H, ceil(W/8)) uint8 -> (..., H, W) uint8 in {0,1}."""
    return np.unpackbits(packed, axis=-1, count=width)


@dataclass
class EpisodeRecord:
    """One episode of a shard: its rows are ``start .. start + length``."""

    scenario: str
    seed: int
    start: int
    length: int
    route_start: int
    route_length: int
    end_reason: str
    collisions: int
    truncated: bool
    info: dict[str, float]
    roads: list = field(default_factory=list)  # (R, 4, 2) world-frame road outlines (format 2)


def write_shard(root: Path, index: int, arrays: dict[str, np.ndarray], episodes: list[EpisodeRecord],
                extra_meta: dict[str, Any]) -> Path:
    """Write a complete shard atomically: into ``shard_N.partial/``, fsync, then rename."""
    final = root / shard_name(index)
    tmp = root / (shard_name(index) + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    checksums = {}
    for name in ARRAYS:
        path = tmp / f"{name}.npy"
        with open(path, "wb") as f:
            np.save(f, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        checksums[name] = sha256_file(path)
    meta = {"format_version": FORMAT_VERSION, "shard_index": index,
            "n_samples": int(len(arrays["states"])), "n_episodes": len(episodes),
            "episodes": [e.__dict__ for e in episodes], "checksums": checksums, **extra_meta}
    with open(tmp / "meta.json", "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    stale = root / (shard_name(index) + ".stale")
    if final.exists():  # a broken shard being rebuilt: move it aside, then swap in the new one
        if stale.exists():
            shutil.rmtree(stale)
        os.replace(final, stale)
    os.replace(tmp, final)
    _fsync_dir(root)  # the rename itself survives a crash
    if stale.exists():  # also one left by a job killed between the two renames
        shutil.rmtree(stale)
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@dataclass
class Shard:
    """A shard opened with memory-mapped arrays."""

    path: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def episodes(self) -> list[EpisodeRecord]:
        return [EpisodeRecord(**e) for e in self.meta["episodes"]]


def read_shard(path: Path, *, verify: bool = False, grid_shape: tuple[int, int] | None = None,
               privileged: bool = False) -> Shard:
    """Open a shard; ``verify`` recomputes checksums; ``privileged`` also opens the privileged
    arrays (``agents``), which only a format-2 shard has. Raises DatasetError naming the file."""
    meta_path = path / "meta.json"
    if not meta_path.exists():
        raise DatasetError(f"{meta_path} is missing; {REPAIR_HINT}")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{meta_path} is not valid JSON ({exc}); {REPAIR_HINT}") from exc
    version = meta.get("format_version")
    if version not in READABLE_VERSIONS:
        raise DatasetError(f"{meta_path} has format version {version}, this release "
                           f"reads versions {', '.join(map(str, READABLE_VERSIONS))}; regenerate the dataset into a new out_dir")
    if privileged and version < 2:
        raise DatasetError(f"{meta_path} is format version {version}: it has no privileged layer (agents.npy), "
                           f"which Learning by Cheating's teacher needs; generate a format-{FORMAT_VERSION} dataset "
                           f"(`python -m observenet.data.generate`, another out_dir)")
    arrays = {}
    wanted = [n for n in ARRAYS if n not in PRIVILEGED_ARRAYS or privileged]
    for name in wanted:
        f = path / f"{name}.npy"
        if not f.exists():
            raise DatasetError(f"{f} is missing; {REPAIR_HINT}")
        if verify and sha256_file(f) != meta["checksums"][name]:
            raise DatasetError(f"{f} does not match its checksum in {meta_path}; {REPAIR_HINT}")
        try:
            arrays[name] = np.load(f, mmap_mode="r")
        except ValueError as exc:  # truncated: numpy cannot map fewer bytes than the header says
            raise DatasetError(f"{f} is truncated or corrupt ({exc}); {REPAIR_HINT}") from exc
    n = meta["n_samples"]
    for name in ("grids", "moving", "states", "commands", "t_s", "episode", *(PRIVILEGED_ARRAYS if privileged else ())):
        if len(arrays[name]) != n:
            raise DatasetError(f"{path / (name + '.npy')} has {len(arrays[name])} rows, meta.json says {n}; {REPAIR_HINT}")
    if grid_shape is not None:
        h, w = grid_shape
        if arrays["grids"].shape[1:] != (h, (w + 7) // 8) or tuple(meta["grid_shape"]) != (h, w):
            raise DatasetError(f"{path} holds grids of {tuple(meta['grid_shape'])} cells, the config asks for "
                               f"{(h, w)}; generate a dataset for this grid (another out_dir) or change the grid config")
    return Shard(path, meta, arrays)
