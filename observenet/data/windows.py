"""Precomputed windows: every training window of a dataset, in the ego frame at its anchor time,
computed once and bit-packed, so that a DataLoader worker's read is a memory-mapped slice and an
unpack instead of eight warps, a route raster and a dense optical flow (about 8 ms per window on
one core, the loader's share of a training step on two cores: docs/experiments/).

The cache lives under ``$OBSERVENET_CACHE/windows/<key>``: the key hashes the dataset's
``meta.json`` (its spec digest and every shard's checksums), the window's shape
(``WindowSpec``), the grid and the sources that compute a window, so a regenerated dataset,
another horizon or changed code never reuses a stale cache. Each
shard's windows are written to a temporary name and renamed when complete: an interrupted build
resumes at the first missing shard.

Per shard ``shard_NNNNN``:
  ``<name>.frames.npy`` (N, F, H, ceil(W/8)) uint8, bit-packed frames, in the order ``FRAME_LAYOUT``:
    tau_i past grids, K future grids, K future moving layers, K motion-prior frames, the route;
  ``<name>.states.npy`` (N, tau_i + K, 4) float32, past then future states in the anchor frame.
Its N windows are those of ``WindowDataset`` over the shard's episodes, in that order.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..cores import limit_threads, threads_per_worker
from ..model.hparams import DEFAULTS as MODEL_DEFAULTS
from ..perception import GridSpec
from .format import DatasetError, pack_grids

WINDOWS_FORMAT_VERSION = 1
FRAME_LAYOUT = ("past_grids", "future_grids", "future_moving", "motion_prior", "route")


@dataclass(frozen=True)
class WindowSpec:
    """The shape of a window: ``tau_i`` past frames and ``horizon_s / frame_dt_s`` future ones,
    ``frame_dt_s`` apart, and the dense flow of its motion prior. Its defaults are the project's
    (``WINDOW``): ``train.py``'s schema, the model and the DataModule take theirs from it."""

    tau_i: int = 5  # past frames in the Augmented Memory: 2 s of history
    horizon_s: float = 5.0  # prediction horizon (train.py's horizon group: 1s 2s 5s 10s 20s)
    frame_dt_s: float = 0.5  # predictor frame spacing, a multiple of the 0.1 s tick
    prior_flow: str = MODEL_DEFAULTS.prior_flow
    # the motion prior's flow from the newest frame and the lidar frame this long before it
    # (a multiple of the 0.1 s tick below frame_dt_s); None: the previous frame, frame_dt_s before
    prior_gap_s: Optional[float] = MODEL_DEFAULTS.prior_gap_s


WINDOW = WindowSpec()


def frame_slices(tau_i: int, k: int) -> dict[str, slice]:
    """Where each of ``FRAME_LAYOUT``'s parts lies along a cached window's frame axis."""
    sizes = {"past_grids": tau_i, "future_grids": k, "future_moving": k, "motion_prior": k, "route": 1}
    out, start = {}, 0
    for name in FRAME_LAYOUT:
        out[name] = slice(start, start + sizes[name])
        start += sizes[name]
    return out


def window_cache_dir(data_dir: str | Path, spec: WindowSpec, grid: GridSpec) -> Path:
    """``<cache_root()>/windows/<key>``; the key hashes the dataset's meta.json, ``spec`` and ``grid``."""
    from .generate import cache_root

    meta_path = Path(data_dir) / "meta.json"
    if not meta_path.exists():
        raise DatasetError(f"{meta_path} is missing: no complete dataset at {data_dir} to precompute windows of")
    blob = json.dumps({"version": WINDOWS_FORMAT_VERSION, "window": asdict(spec), "grid": asdict(grid),
                       "dataset": hashlib.sha256(meta_path.read_bytes()).hexdigest(),
                       "code": _code_fingerprint()}, sort_keys=True)
    return cache_root() / "windows" / hashlib.sha256(blob.encode()).hexdigest()[:12]


def _code_fingerprint() -> str:
    """A hash of the sources that compute a window (the cutting, the warps, the route raster, the
    motion prior): a changed computation never reuses windows of the old one (a changed comment
    rebuilds them too: 7 min for the 90K default)."""
    from . import dataset
    from ..perception import grid as grid_module, motion, warp

    h = hashlib.sha256()
    for module in (dataset, grid_module, motion, warp):
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()[:16]


def _shard_files(out: Path, name: str) -> tuple[Path, Path]:
    return out / f"{name}.frames.npy", out / f"{name}.states.npy"


def _build_shard(args) -> tuple[str, int]:
    """Every window of one shard, written atomically; returns (shard name, windows)."""
    from .dataset import WindowDataset, list_episodes

    data_dir, out, shard_i, spec, grid = args
    paths, refs = list_episodes(Path(data_dir))
    name = paths[shard_i].name
    frames_path, states_path = _shard_files(out, name)
    if frames_path.exists() and states_path.exists():
        return name, len(np.load(states_path, mmap_mode="r"))
    ds = WindowDataset(data_dir, [e for e in refs if e.shard == shard_i], shard_paths=paths, grid=grid,
                       tau_i=spec.tau_i, horizon_s=spec.horizon_s, frame_dt_s=spec.frame_dt_s,
                       with_moving=True, motion_prior=True, prior_flow=spec.prior_flow, prior_gap_s=spec.prior_gap_s)
    n, f = len(ds), frame_slices(spec.tau_i, ds.k)[FRAME_LAYOUT[-1]].stop
    tmp_frames, tmp_states = frames_path.with_suffix(".tmp.npy"), states_path.with_suffix(".tmp.npy")
    frames = np.lib.format.open_memmap(tmp_frames, "w+", np.uint8, (n, f, grid.cells, (grid.cells + 7) // 8))
    states = np.lib.format.open_memmap(tmp_states, "w+", np.float32, (n, spec.tau_i + ds.k, 4))
    for i in range(n):  # one window at a time: each is WindowDataset's own computation
        item = ds.compute(i)
        frames[i] = pack_grids(np.concatenate([item[k].numpy().reshape(-1, *grid.shape) for k in FRAME_LAYOUT]))
        states[i, :spec.tau_i] = item["past_states"].numpy()
        states[i, spec.tau_i:] = item["future_states"].numpy()
    frames.flush(), states.flush()
    del frames, states
    os.replace(tmp_states, states_path)
    os.replace(tmp_frames, frames_path)
    return name, n


def build_windows(data_dir: str | Path, spec: WindowSpec, grid: GridSpec, *, workers: int = 2,
                  progress: bool = True) -> Path:
    """Precompute every window of the dataset at ``data_dir`` (skipping shards already done) and
    return the cache directory; its ``meta.json`` is written last, when every shard is there."""
    from .dataset import check_grid_shape, list_episodes

    paths, _ = list_episodes(Path(data_dir))
    check_grid_shape(paths, grid)
    out = window_cache_dir(data_dir, spec, grid)
    if (out / "meta.json").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(str(data_dir), out, i, spec, grid) for i in range(len(paths))]
    from tqdm import tqdm

    counts = {}
    with tqdm(total=len(jobs), desc=f"precomputing windows -> {out}", unit="shard", disable=not progress) as bar:
        if workers > 1:
            import multiprocessing as mp
            with mp.get_context("spawn").Pool(workers, initializer=limit_threads,
                                              initargs=(threads_per_worker(workers), False)) as pool:
                for name, n in pool.imap_unordered(_build_shard, jobs):
                    counts[name] = n
                    bar.update()
        else:
            for name, n in map(_build_shard, jobs):
                counts[name] = n
                bar.update()
    meta = {"version": WINDOWS_FORMAT_VERSION, "data_dir": str(data_dir), "window": asdict(spec),
            "grid": asdict(grid), "layout": list(FRAME_LAYOUT), "windows": dict(sorted(counts.items()))}
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, out / "meta.json")
    return out


def open_shard_windows(cache: Path, name: str, expected: int) -> tuple[np.ndarray, np.ndarray]:
    """The memory-mapped (frames, states) of one shard; DatasetError naming the file if absent
    or not of ``expected`` windows."""
    frames_path, states_path = _shard_files(cache, name)
    try:
        frames, states = np.load(frames_path, mmap_mode="r"), np.load(states_path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{cache}: precomputed windows of {name} unreadable ({exc}); delete {cache} "
                           f"to rebuild it") from exc
    if len(frames) != expected or len(states) != expected:
        raise DatasetError(f"{frames_path} holds {len(frames)} windows, the dataset has {expected}; delete "
                           f"{cache} to rebuild it")
    return frames, states


__all__ = ["FRAME_LAYOUT", "WINDOW", "WindowSpec", "build_windows", "frame_slices", "open_shard_windows",
           "window_cache_dir"]
