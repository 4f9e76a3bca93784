"""Windows of the recorded dataset for training: ``tau_i`` past and ``K`` future frames.

Every window lies inside one episode. Its frames are re-expressed in the ego frame at the
window's anchor time ``t`` (the newest past frame): grids are warped with the recorded poses,
states rotated and translated, and the reference route is rasterised in that frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..dynamics import VehicleLimits
from ..malloc import keep_freed_memory
from ..perception import GridSpec, rasterise_route, warp_grids
from ..perception.motion import constant_velocity
from .format import REPAIR_HINT, DatasetError, read_shard, shard_name, unpack_grids
from .privileged import VEHICLE_FRAMES_BACK, privileged_bev, shard_body

TICK_DT_S = 0.1  # the simulator's control tick: one recorded sample per tick
WORKER_MMAP_THRESHOLD_BYTES = 8 << 20  # glibc malloc in the processes that read windows
WORKER_TRIM_THRESHOLD_BYTES = 256 << 20


def _whole_multiple(value: float, unit: float, error: str) -> int:
    """``value / unit``, which must be a whole number >= 1 (to 1e-6); ValueError(error) if not."""
    ratio = value / unit
    if value <= 0 or round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(error)
    return int(round(ratio))


def frame_stride(frame_dt_s: float, tick_dt_s: float = TICK_DT_S) -> int:
    """Ticks per predictor frame; ``frame_dt_s`` must be a positive multiple of the tick."""
    return _whole_multiple(frame_dt_s, tick_dt_s,
                           f"frame_dt_s={frame_dt_s} must be a positive multiple of the {tick_dt_s} s control tick")


def horizon_frames(horizon_s: float, frame_dt_s: float) -> int:
    """K = horizon_s / frame_dt_s, which must be a positive integer."""
    return _whole_multiple(horizon_s, frame_dt_s,
                           f"horizon_s={horizon_s} must be a positive multiple of frame_dt_s={frame_dt_s}")


def prior_gap_ticks(prior_gap_s: float, frame_dt_s: float, tick_dt_s: float = TICK_DT_S) -> int:
    """Ticks between the newest frame and the lidar frame the motion prior's flow starts from;
    ``prior_gap_s`` must be a positive multiple of the tick shorter than ``frame_dt_s``."""
    gap = _whole_multiple(prior_gap_s, tick_dt_s,
                          f"prior_gap_s={prior_gap_s} must be a positive multiple of the {tick_dt_s} s control tick")
    if gap >= frame_stride(frame_dt_s, tick_dt_s):
        raise ValueError(f"prior_gap_s={prior_gap_s} must be shorter than frame_dt_s={frame_dt_s} "
                         f"(null: the flow between the two newest frames)")
    return gap


def to_frame(states: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World-frame states (T, 4) ``[x, y, v, phi]`` in the ego frame at ``pose`` (x, y, phi)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = states[:, 0] - pose[0], states[:, 1] - pose[1]
    out = np.empty_like(states)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = states[:, 2]
    out[:, 3] = (states[:, 3] - pose[2] + np.pi) % (2 * np.pi) - np.pi
    return out


@dataclass(frozen=True)
class EpisodeRef:
    shard: int  # index into the dataset's shard list
    episode: int  # index within the shard
    scenario: str
    seed: int
    start: int
    length: int
    end_reason: str = ""  # the recorded episode's (collision, timeout, completed, truncated)


def list_episodes(root: Path) -> tuple[list[Path], list[EpisodeRef]]:
    """The shards and episodes of a complete dataset; DatasetError naming the file if not."""
    root = Path(root)
    meta_path = root / "meta.json"
    if not root.is_dir():
        raise DatasetError(f"dataset directory {root} does not exist; generate it with "
                           f"`python -m observenet.data.generate out_dir={root}`")
    if not meta_path.exists():
        raise DatasetError(f"{meta_path} is missing: the dataset is incomplete; {REPAIR_HINT} (out_dir={root})")
    meta = json.loads(meta_path.read_text())
    paths, refs = [], []
    for i, sh in enumerate(meta["shards"]):
        path = root / sh["name"]
        shard = read_shard(path)
        paths.append(path)
        for j, e in enumerate(shard.episodes):
            refs.append(EpisodeRef(i, j, e.scenario, e.seed, e.start, e.length, e.end_reason))
    return paths, refs


def split_episodes(refs: list[EpisodeRef], seed: int = 0,
                   fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)) -> dict[str, list[EpisodeRef]]:
    """80/10/10 by episode (never by window): a seeded permutation cut at the fractions, each
    split non-empty when there are at least three episodes."""
    order = np.random.default_rng(seed).permutation(len(refs))
    n = len(refs)
    n_val = max(1, int(round(fractions[1] * n))) if n >= 3 else 0
    n_test = max(1, int(round(fractions[2] * n))) if n >= 3 else 0
    n_train = n - n_val - n_test
    idx = {"train": order[:n_train], "val": order[n_train:n_train + n_val], "test": order[n_train + n_val:]}
    return {k: [refs[i] for i in sorted(v)] for k, v in idx.items()}


@dataclass(frozen=True)
class LoggedScene:
    """A window's logged world around its anchor (``WindowDataset.logged_scene``), world frame.

    ego (4,) the ego's ``[x, y, v, phi]`` at the anchor; agents (F, M, 4) every other vehicle's
    ``[x, y, v, phi]`` at the asked frames (NaN rows: no vehicle); body: their shared rectangle;
    roads (R, 4, 2) the road outlines; route_xy_m (P, 2) the reference route; episode: the
    episode's record in its shard's meta.json (scenario, seed, info, ...)."""

    ego: np.ndarray
    agents: np.ndarray
    body: VehicleLimits
    roads: np.ndarray
    route_xy_m: np.ndarray
    episode: dict

    @property
    def pose(self) -> np.ndarray:
        """(3,) the anchor's ``[x, y, phi]``."""
        return self.ego[[0, 1, 3]]


class WindowDataset(Dataset):
    """Windows over ``episodes`` of the dataset at ``root``.

    Each item is a dict of float32 tensors:
      past_grids (tau_i, H, W), future_grids (K, H, W), route (H, W) in {0, 1};
      past_states (tau_i, 4), future_states (K, 4): ``[x, y, v, phi]`` in the anchor frame;
      future_moving (K, H, W) only with ``with_moving`` (evaluation label, never an input);
      motion_prior (K, H, W) only with ``motion_prior``: ``constant_velocity(past_grids, K, prior_flow)``;
      privileged (5, H, W) only with ``with_privileged``: the ground-truth bird's-eye view of
      ``observenet.data.privileged`` (LBC's teacher input; format-2 datasets; ObserveNet never asks).
    Shards are memory-mapped lazily in each DataLoader worker. With ``windows`` (a cache of
    ``observenet.data.windows.build_windows`` for this dataset, ``tau_i``, horizon, frame and
    ``prior_flow``) each item is read from it: the same tensors, to the bit (tested).
    """

    def __init__(self, root: str | Path, episodes: list[EpisodeRef], *, shard_paths: list[Path],
                 grid: GridSpec, tau_i: int, horizon_s: float, frame_dt_s: float, with_moving: bool = False,
                 motion_prior: bool = False, prior_flow: str = "farneback", windows: str | Path | None = None,
                 with_privileged: bool = False, prior_gap_s: float | None = None):
        if tau_i < 1:
            raise ValueError(f"tau_i={tau_i} must be >= 1")
        if with_privileged and tau_i <= max(VEHICLE_FRAMES_BACK):
            raise ValueError(f"tau_i={tau_i}: the privileged view needs {max(VEHICLE_FRAMES_BACK) + 1} past frames")
        self.root = Path(root)
        self.grid = grid
        self.tau_i = tau_i
        self.stride = frame_stride(frame_dt_s)
        self.k = horizon_frames(horizon_s, frame_dt_s)
        self.with_moving = with_moving
        self.with_privileged = with_privileged
        self.motion_prior = motion_prior
        self.prior_flow = prior_flow
        # the prior's flow from the lidar frame prior_gap ticks before the anchor (None: the previous frame)
        self.prior_gap = None if prior_gap_s is None else prior_gap_ticks(prior_gap_s, frame_dt_s)
        self.shard_paths = list(shard_paths)
        before, after = (tau_i - 1) * self.stride, self.k * self.stride
        anchors = [np.stack([np.full(e.length - before - after, e.shard),
                             np.arange(e.start + before, e.start + e.length - after),
                             np.full(e.length - before - after, e.episode)], 1)
                   for e in episodes if e.length > before + after]
        self.index = np.concatenate(anchors) if anchors else np.zeros((0, 3), np.int64)
        self._shards: dict[tuple[str, int], object] = {}
        self._pid = None
        self.windows = Path(windows) if windows is not None else None
        if self.windows is not None:
            from .windows import frame_slices
            self._window_pos, self._window_counts = self._cached_positions(before, after)
            self._frame_slices = frame_slices(tau_i, self.k)

    def _cached_positions(self, before: int, after: int) -> tuple[np.ndarray, dict[int, int]]:
        """Each window's row in its shard's cache (which holds the windows of all the shard's
        episodes, in order), and each shard's number of cached windows."""
        _, refs = list_episodes(self.root)
        counts: dict[int, int] = {}
        first = {}  # (shard, episode) -> (row of its first window, its first anchor tick)
        for e in refs:
            n = max(0, e.length - before - after)
            first[(e.shard, e.episode)] = (counts.get(e.shard, 0), e.start + before)
            counts[e.shard] = counts.get(e.shard, 0) + n
        if len(self.index) == 0:
            return np.zeros(0, np.int64), counts
        episodes, inverse = np.unique(self.index[:, [0, 2]], axis=0, return_inverse=True)
        base = np.array([first[(int(s), int(ep))] for s, ep in episodes], np.int64)  # per episode, not window
        inverse = inverse.reshape(-1)
        pos = base[inverse, 0] + self.index[:, 1] - base[inverse, 1]
        return pos, counts

    def __len__(self) -> int:
        return len(self.index)

    def _opened(self) -> dict:
        """This process's open shards: memory maps are per process, so each worker reopens them."""
        if self._pid != os.getpid():
            self._shards, self._pid = {}, os.getpid()
            # a window's arrays (0.1-1 MB each) from the heap, not a fresh mmap per array
            keep_freed_memory(WORKER_MMAP_THRESHOLD_BYTES, WORKER_TRIM_THRESHOLD_BYTES)
        return self._shards

    def _shard(self, i: int):
        opened = self._opened()
        if ("shard", i) not in opened:
            opened["shard", i] = read_shard(self.shard_paths[i], grid_shape=(self.grid.cells, self.grid.cells),
                                            privileged=self.with_privileged)
        return opened["shard", i]

    def _shard_windows(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        opened = self._opened()
        if ("windows", i) not in opened:
            from .windows import open_shard_windows
            opened["windows", i] = open_shard_windows(self.windows, self.shard_paths[i].name,
                                                      self._window_counts.get(i, 0))
        return opened["windows", i]

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        if self.windows is None:
            return self.compute(item)
        frames, states = self._shard_windows(int(self.index[item, 0]))
        pos = int(self._window_pos[item])
        g = unpack_grids(np.asarray(frames[pos]), self.grid.cells)  # (F, H, W) uint8
        sl = self._frame_slices
        st = states[pos]
        out = {"past_grids": g[sl["past_grids"]], "future_grids": g[sl["future_grids"]], "route": g[sl["route"]][0],
               "past_states": st[:self.tau_i], "future_states": st[self.tau_i:]}
        if self.motion_prior:
            out["motion_prior"] = g[sl["motion_prior"]]
        if self.with_moving:
            out["future_moving"] = g[sl["future_moving"]]
        if self.with_privileged:
            out["privileged"] = self.privileged(item)
        # astype copies: float32 tensors of their own, off the read-only map, only of the parts served
        return {k: torch.from_numpy(v.astype(np.float32)) for k, v in out.items()}

    def privileged(self, item: int) -> np.ndarray:
        """(5, H, W) uint8: window ``item``'s privileged bird's-eye view at its anchor."""
        scene = self.logged_scene(item, [-back for back in VEHICLE_FRAMES_BACK])
        return privileged_bev(scene.agents, scene.body, scene.roads, scene.route_xy_m, scene.pose, self.grid)

    def logged_scene(self, item: int, frames: list[int] | np.ndarray) -> "LoggedScene":
        """What the privileged layer logged around window ``item``'s anchor: the other vehicles'
        states at ``frames`` (frame offsets of ``frame_dt_s`` from the anchor, within the window:
        ``-(tau_i - 1) .. K``), the roads, the route and the episode (format-2 datasets)."""
        shard_i, t, ep = (int(v) for v in self.index[item])
        frames = np.asarray(frames, np.int64)
        if frames.size and (frames.min() < -(self.tau_i - 1) or frames.max() > self.k):
            raise ValueError(f"frames {frames.tolist()} reach outside the window (-{self.tau_i - 1} .. {self.k})")
        shard = self._shard(shard_i)
        a, e = shard.arrays, shard.meta["episodes"][ep]
        route = np.asarray(a["routes"][e["route_start"]:e["route_start"] + e["route_length"]], np.float64)
        return LoggedScene(ego=np.asarray(a["states"][t], np.float64),
                           agents=np.asarray(a["agents"][t + frames * self.stride], np.float64),
                           body=shard_body(shard.meta), roads=np.asarray(e.get("roads", []), np.float64).reshape(-1, 4, 2),
                           route_xy_m=route, episode=dict(e))

    def compute(self, item: int) -> dict[str, torch.Tensor]:
        """Window ``item`` computed from the shards (what the window cache holds)."""
        shard_i, t, ep = (int(v) for v in self.index[item])
        shard = self._shard(shard_i)
        a = shard.arrays
        past = np.arange(t - (self.tau_i - 1) * self.stride, t + 1, self.stride)
        future = np.arange(t + self.stride, t + (self.k + 1) * self.stride, self.stride)
        states = np.asarray(a["states"][past[0]:future[-1] + 1], np.float64)
        off = past[0]
        poses = states[:, [0, 1, 3]]
        anchor = poses[t - off]
        w = self.grid.cells
        grids = unpack_grids(np.asarray(a["grids"][np.concatenate([past, future])]), w)
        layers = [grids[self.tau_i:]]  # the future frames' layers, warped together as channels
        if self.with_moving:
            layers.append(unpack_grids(np.asarray(a["moving"][future]), w))
        future_w = warp_grids(np.stack(layers, 1), poses[future - off], anchor, self.grid)  # (K, layers, H, W)
        past_w = warp_grids(grids[:self.tau_i], poses[past - off], anchor, self.grid)
        e = shard.meta["episodes"][ep]
        route = np.asarray(a["routes"][e["route_start"]:e["route_start"] + e["route_length"]], np.float64)
        out = {
            "past_grids": torch.from_numpy(past_w.astype(np.float32)),
            "future_grids": torch.from_numpy(future_w[:, 0].astype(np.float32)),
            "route": torch.from_numpy(rasterise_route(route, anchor, self.grid).astype(np.float32)),
            "past_states": torch.from_numpy(to_frame(states[past - off], anchor).astype(np.float32)),
            "future_states": torch.from_numpy(to_frame(states[future - off], anchor).astype(np.float32)),
        }
        if self.motion_prior:  # the network's input, computed in the DataLoader's workers
            recent, gap_frames = None, 1.0
            if self.prior_gap is not None:
                r = t - self.prior_gap
                recent = warp_grids(unpack_grids(np.asarray(a["grids"][r:r + 1]), w),
                                    np.asarray(a["states"][r:r + 1], np.float64)[:, [0, 1, 3]], anchor, self.grid)[0]
                gap_frames = self.prior_gap / self.stride
            out["motion_prior"] = torch.from_numpy(constant_velocity(
                past_w, self.k, self.prior_flow, recent=recent, recent_gap_frames=gap_frames).astype(np.float32))
        if self.with_moving:
            out["future_moving"] = torch.from_numpy(future_w[:, 1].astype(np.float32))
        if self.with_privileged:
            out["privileged"] = torch.from_numpy(self.privileged(item).astype(np.float32))
        return out


def check_grid_shape(paths: list[Path], grid: GridSpec) -> None:
    """DatasetError naming the first shard's meta.json if the dataset's grids are not ``grid``'s."""
    meta = json.loads((paths[0] / "meta.json").read_text())
    if tuple(meta["grid_shape"]) != (grid.cells, grid.cells):
        raise DatasetError(f"{paths[0] / 'meta.json'}: the dataset's grids are {tuple(meta['grid_shape'])} cells, "
                           f"the config asks for {(grid.cells, grid.cells)}; point data_dir at a dataset made "
                           f"with this grid, or let the DataModule generate one")


def open_splits(root: str | Path, *, grid: GridSpec, tau_i: int, horizon_s: float, frame_dt_s: float,
                split_seed: int = 0, with_moving: bool = False,
                test_scenarios: tuple[str, ...] = (), motion_prior: bool = False,
                prior_flow: str = "farneback", windows: str | Path | None = None,
                with_privileged: bool = False, drop_before_collision_s: float = 0.0,
                prior_gap_s: float | None = None) -> dict[str, WindowDataset]:
    """Train/val/test WindowDatasets (the test split with the moving layer); ``test_scenarios``
    keeps only those scenarios' episodes in the test split (empty: all); ``with_privileged``:
    every split serves the privileged view (LBC's teacher; never ObserveNet's);
    ``drop_before_collision_s``: an episode that ended in a collision loses its last seconds, so
    no window reaches into them (LBC's on-policy data: what led to a crash is no example)."""
    paths, refs = list_episodes(Path(root))
    cut = int(round(drop_before_collision_s / TICK_DT_S))
    if cut > 0:
        refs = [replace(e, length=max(0, e.length - cut)) if e.end_reason == "collision" else e for e in refs]
    check_grid_shape(paths, grid)
    splits = split_episodes(refs, split_seed)
    if test_scenarios:
        present = {e.scenario for e in refs}
        unknown = [s for s in test_scenarios if s not in present]
        if unknown:
            raise DatasetError(f"eval scenarios {unknown} are not in the dataset at {root} "
                               f"(it holds {sorted(present)})")
        splits["test"] = [e for e in splits["test"] if e.scenario in test_scenarios]
    return {name: WindowDataset(root, eps, shard_paths=paths, grid=grid, tau_i=tau_i, horizon_s=horizon_s,
                                frame_dt_s=frame_dt_s, with_moving=with_moving or name == "test",
                                motion_prior=motion_prior, prior_flow=prior_flow, windows=windows,
                                with_privileged=with_privileged, prior_gap_s=prior_gap_s)
            for name, eps in splits.items()}


__all__ = ["WindowDataset", "EpisodeRef", "LoggedScene", "frame_stride", "horizon_frames", "list_episodes", "open_splits", "prior_gap_ticks",
           "split_episodes", "to_frame", "shard_name"]
