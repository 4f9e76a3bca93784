"""The Augmented Memory: the last ``tau_i`` occupancy grids and ego states, one frame every
``frame_dt_s``, in preallocated ring buffers.

``push`` is called every control tick; a tick is kept when ``frame_dt_s`` has passed since the
last kept one (half a tick of tolerance), so with ``frame_dt_s = k * tick_dt_s`` one tick in k
is kept and a skipped tick does not shift the schedule of later ones by more than a tick.
"""

from __future__ import annotations

import math
import numbers
import os
from collections import deque

import numpy as np

from .perception.grid import GridSpec
from .perception.warp import warp_grids

_RATIO_TOL = 1e-6


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


class AugmentedMemory:
    """Ring buffer of the last ``tau_i`` frames: grids (H, W) uint8, states ``[x, y, v, phi]``
    float32 and times float64 (s).

    tau_i: frames kept (the network's history length).
    frame_dt_s: time between kept frames, a positive integer multiple of ``tick_dt_s``.
    tick_dt_s: the control tick at which ``push`` is called.
    """

    def __init__(self, tau_i: int, frame_dt_s: float, tick_dt_s: float = 0.1):
        if not isinstance(tau_i, numbers.Integral) or isinstance(tau_i, bool) or tau_i < 1:
            raise ValueError(f"tau_i must be an integer >= 1, got {tau_i!r}")
        if not (_is_real(tick_dt_s) and math.isfinite(tick_dt_s) and tick_dt_s > 0):
            raise ValueError(f"tick_dt_s must be a finite number > 0, got {tick_dt_s!r}")
        ratio = float(frame_dt_s) / float(tick_dt_s) if _is_real(frame_dt_s) else float("nan")
        if not (math.isfinite(ratio) and round(ratio) >= 1 and abs(ratio - round(ratio)) <= _RATIO_TOL * ratio):
            raise ValueError(f"frame_dt_s must be a positive integer multiple of the tick "
                             f"tick_dt_s = {tick_dt_s} s, got frame_dt_s = {frame_dt_s!r} s")
        self.tau_i = int(tau_i)
        self.frame_dt_s = float(frame_dt_s)
        self.tick_dt_s = float(tick_dt_s)
        self.stride = int(round(ratio))  # ticks per kept frame
        self._grids: np.ndarray | None = None  # (tau_i, H, W) uint8, allocated on the first push
        self._states = np.zeros((self.tau_i, 4), dtype=np.float32)
        self._times = np.zeros(self.tau_i, dtype=np.float64)
        self._trees: deque = deque(maxlen=self.tau_i)
        # every tick since the newest kept frame's predecessor: the lidar frames between kept
        # ones, for a motion prior taken over a shorter gap (``recent_in``)
        self._ticks: deque = deque(maxlen=self.stride)
        self._before_newest: list = []  # (t, grid, state) of the ticks before the newest frame, oldest first
        self._has_trees = False
        self._next = 0  # slot of the next frame
        self._count = 0  # frames held
        self._last_push_s = -math.inf
        self._last_kept_s = -math.inf

    # -- filling ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every frame (e.g. at the start of an episode); buffers are kept."""
        self._next = self._count = 0
        self._last_push_s = self._last_kept_s = -math.inf
        self._trees.clear()
        self._has_trees = False
        self._ticks.clear()
        self._before_newest = []

    def push(self, t_s: float, grid: np.ndarray, state, tree=None) -> bool:
        """Offer the tick at time ``t_s``; returns True when it was kept as a frame.

        grid: (H, W) occupancy (values cast to uint8); state: ``[x, y, v, phi]`` (an
        ``EgoState`` works too); tree: optionally the frame's OcTree (``Perception.occupancy_with_octree``),
        kept alongside (for ``save_trees``). Times must increase from push to push.
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if t <= self._last_push_s:
            raise ValueError(f"push times must increase: got t_s = {t} after {self._last_push_s} "
                             f"(call reset() to start a new episode)")
        self._last_push_s = t
        g = np.asarray(grid)
        if g.ndim != 2:
            raise ValueError(f"grid must have shape (H, W), got {g.shape}")
        if t - self._last_kept_s < self.frame_dt_s - 0.5 * self.tick_dt_s:
            st = state.as_array() if hasattr(state, "as_array") else state
            self._ticks.append((t, g.astype(np.uint8), np.array(st, dtype=np.float64).reshape(-1)))
            return False
        if self._grids is None or self._grids.shape[1:] != g.shape:
            if self._count:
                raise ValueError(f"grid shape {g.shape} differs from the held frames' "
                                 f"{self._grids.shape[1:]}")
            self._grids = np.zeros((self.tau_i, *g.shape), dtype=np.uint8)
        st = state.as_array() if hasattr(state, "as_array") else state
        st = np.asarray(st, dtype=np.float64).reshape(-1)
        if st.shape != (4,):
            raise ValueError(f"state must be [x, y, v, phi], got shape {st.shape}")
        i = self._next
        self._grids[i] = g
        self._states[i] = st
        self._times[i] = t
        if tree is not None or self._has_trees:
            if not self._has_trees and self._count:
                self._trees.extend([None] * self._count)  # keep trees aligned with frames
            self._has_trees = True
            self._trees.append(tree)
        self._next = (i + 1) % self.tau_i
        self._count = min(self._count + 1, self.tau_i)
        self._last_kept_s = t
        self._before_newest = list(self._ticks)
        self._ticks.clear()
        return True

    # -- reading ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._count

    @property
    def ready(self) -> bool:
        """True once ``tau_i`` frames are held."""
        return self._count == self.tau_i

    def _order(self) -> np.ndarray:
        if self._count == 0:
            raise RuntimeError("AugmentedMemory holds no frames yet")
        start = (self._next - self._count) % self.tau_i
        return (start + np.arange(self._count)) % self.tau_i

    def frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(grids (n, H, W) uint8, states (n, 4) float32, times (n,)) oldest first, copies;
        n = ``len(self)``, which is ``tau_i`` once ``ready``."""
        idx = self._order()
        return self._grids[idx], self._states[idx], self._times[idx]

    def frames_in(self, pose_to=None, spec: GridSpec | None = None) -> np.ndarray:
        """The held grids warped into the ego frame at ``pose_to = (x, y, phi)`` (default: the
        newest frame's pose), oldest first, (n, H, W) uint8. spec: the grids' GridSpec
        (default ``GridSpec()``); it must match their shape."""
        grids, states, _ = self.frames()
        spec = spec or GridSpec()
        if grids.shape[1:] != spec.shape:
            raise ValueError(f"spec describes {spec.shape} grids, the memory holds {grids.shape[1:]}")
        poses = states[:, [0, 1, 3]].astype(np.float64)
        if pose_to is None:
            pose_to = poses[-1]
        return warp_grids(grids, poses, pose_to, spec)

    def recent_in(self, gap_ticks: int, spec: GridSpec | None = None) -> np.ndarray | None:
        """The lidar grid pushed ``gap_ticks`` ticks before the newest frame, warped into that
        frame's ego frame, (H, W) uint8; None when that tick was not pushed (the episode's
        first frame, or a skipped tick). ``gap_ticks`` < the ticks per frame."""
        if not 1 <= gap_ticks < self.stride:
            raise ValueError(f"gap_ticks={gap_ticks} must be in [1, {self.stride - 1}] (the ticks between two frames)")
        if len(self._before_newest) < gap_ticks:
            return None
        t, grid, state = self._before_newest[-gap_ticks]
        newest = self._order()[-1]
        if abs(self._times[newest] - t - gap_ticks * self.tick_dt_s) > 0.5 * self.tick_dt_s:
            return None
        spec = spec or GridSpec()
        pose = state[[0, 1, 3]]
        return warp_grids(grid[None], pose[None], self._states[newest][[0, 1, 3]].astype(np.float64), spec)[0]

    @property
    def trees(self) -> list:
        """The frames' OcTrees oldest first (None where a frame had none); [] if none pushed."""
        return list(self._trees) if self._has_trees else []

    def save_trees(self, directory: str) -> list[str]:
        """Write the held OcTrees as OctoMap .bt files ``frame_{i:03d}.bt`` (oldest first,
        i = 0..n-1); returns the paths written. Note: OctoMap's writeBinary converts each tree
        to maximum likelihood and prunes it."""
        os.makedirs(directory, exist_ok=True)
        paths = []
        for i, tree in enumerate(self.trees):
            if tree is None:
                continue
            path = os.path.join(directory, f"frame_{i:03d}.bt")
            tree.writeBinary(path)
            paths.append(path)
        return paths


def motion_prior(memory: AugmentedMemory, grids: np.ndarray, k: int, flow: str, prior_gap_s: float | None,
                 spec: GridSpec) -> np.ndarray:
    """(K, H, W) uint8: ``constant_velocity`` of ``grids`` (``network_inputs``' frames), as
    ``WindowDataset`` computes a window's motion prior: with ``prior_gap_s``, its flow from the
    lidar frame that long before the newest (``recent_in``; the two newest frames when the memory
    does not hold that tick)."""
    from .data.dataset import prior_gap_ticks
    from .perception.motion import constant_velocity

    recent, gap_frames = None, 1.0
    if prior_gap_s is not None:
        gap = prior_gap_ticks(prior_gap_s, memory.frame_dt_s, memory.tick_dt_s)
        recent = memory.recent_in(gap, spec)
        gap_frames = gap / memory.stride
    return constant_velocity(grids, k, flow, recent=recent, recent_gap_frames=gap_frames)


def network_inputs(memory: AugmentedMemory, route_xy_world, spec: GridSpec
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A learned driver's inputs from a ready memory, as ``WindowDataset`` serves them in
    training: (grids (tau_i, H, W) float32, the held frames warped into the newest frame's ego
    frame; states (tau_i, 4) float32 ``[x, y, v, phi]`` in that frame; route (H, W) float32, the
    reference route rasterised there)."""
    from .data.dataset import to_frame
    from .perception.grid import rasterise_route

    _, states_w, _ = memory.frames()
    anchor = np.asarray(states_w[-1], np.float64)[[0, 1, 3]]
    grids = memory.frames_in(spec=spec).astype(np.float32)
    states = to_frame(np.asarray(states_w, np.float64), anchor).astype(np.float32)
    route = rasterise_route(route_xy_world, anchor, spec).astype(np.float32)
    return grids, states, route

