"""Dynamic Window Approach for the Ackermann model, after ROS ``dwa_local_planner``.

One planning call, all in the grid's frame (the ego frame at the planning time: +x forward, +y
left, metres):

1. **Dynamic window**: target speeds reachable within ``window_s`` from the current speed at the
   acceleration / deceleration limits (plus a full stop), and, per target speed, target steering
   angles reachable within ``window_s`` at the steering-rate limit and below the lateral
   acceleration limit ``v^2 tan(delta) / L <= max_lat_accel_mps2``. ``n_speed x n_steer``
   samples (+ ``n_steer`` stop samples).
2. **Forward simulation** of every sample over ``sim_time_s`` in steps of ``dt_s``: speed and
   steering ramp from the current values to the sample's targets at the limits, then hold (so
   every candidate is dynamically feasible), and eq. 2 is integrated exactly along the arcs
   (``dynamics.arc_rollout``): (S, T + 1, 4) in one vectorised pass, no loop over samples.
3. **Collision check**: the body box (4.5 x 2.32 m) is covered by ``n_discs`` discs along its
   centreline; the obstacle distance field is ``cv2.distanceTransform`` of the free cells. A
   candidate is infeasible if at any step after the start a disc centre lies closer than
   ``radius + collision_margin_m`` to an occupied cell. With a stack of fields at frame times
   (``plan_in_time``) a candidate's state at time ``t0 + tau`` is checked against the field for
   that time, linearly interpolated between the two nearest frames (space-time checking).
   A start already closer than that (the discs overhang the body) relaxes the bound to "no
   closer than the start, less ``escape_tolerance_m``", so that there is always a way out.
4. **Costs** (weights in ``DWAConfig``, natural units): mean distance to the reference path,
   distance of the end point to the local goal (``lookahead_m`` ahead along the path),
   clearance (obstacle proximity below ``clearance_scale_m``), speed preference (mean
   ``|v - v_target|``), steering change and, for the temporal planner, optional priors
   (``StatePrior``: the predicted states, the previous tick's plan; their weighted costs add).
   The cheapest feasible sample wins. If none is feasible the fallback is braking at
   ``max_decel_mps2`` with the steering held; ``DWAResult.fallback`` flags it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from sim_pybullet.route import Polyline, resample, wrap_angle

from ..dynamics import VehicleLimits, arc_rollout, ramp
from ..perception.grid import GridSpec
from .trajectory import Trajectory


@dataclass(frozen=True)
class DWAConfig:
    """DWA parameters. Defaults are sized for a passenger car at ~10 m/s on a 0.8 m grid.

    The road bounds are distances from the reference path, the centre of the right lane of a
    two-lane road (3.5 m lanes, 1.5 m shoulders): right kerb 1.75 + 1.5 m, left kerb
    1.75 + 3.5 + 1.5 m, checked at the path-cost steps. Measurements behind the defaults:
    docs/experiments/ and docs/planning.md.
    """

    # Forward simulation: 3 s covers braking from 10 m/s at 6 m/s^2 plus reaction; 0.1 s steps
    # keep the discs' travel per step (<= 2 m at 20 m/s) below twice their 1.38 m radius.
    sim_time_s: float = 3.0
    dt_s: float = 0.1
    # Targets reachable within 1 s: a car has to commit to speed changes over longer than one
    # tick to brake in time (ROS uses the controller period).
    window_s: float = 1.0
    n_speed: int = 7  # speed targets across the window (0.5-1.5 m/s apart at 10 m/s)
    n_steer: int = 15  # steering targets, odd so that "straight" / "hold" is a sample
    include_stop: bool = True  # always offer a full stop, whatever the window
    target_speed_mps: float = 10.0  # preferred speed (the scenarios' reference speed)
    # Speed cap, times the preferred speed (or the current speed if higher): a car closing from
    # behind is let pass, not outrun into its cut-in.
    max_speed_ratio: float = 1.1
    max_lat_accel_mps2: float = 4.0  # 0.4 g: comfortable, below tyre friction and the expert's bound
    occupied_threshold: float = 0.5  # a cell with value > this is occupied (grids in [0, 1])
    n_discs: int = 3  # 3 discs of radius 1.38 m cover the 4.5 x 2.32 m body
    # Margin beyond the discs: absorbs the interpolation of distances between cells and frames
    # and the controller's tracking error.
    collision_margin_m: float = 0.3
    clearance_scale_m: float = 2.0  # clearance below this (beyond the margin) is penalised
    lookahead_m: float = 30.0  # local goal this far along the path (10 m/s x sim_time_s)
    path_spacing_m: float = 2.0  # path resampled to this; chord error 2^2 / (8 R) = 2.5 cm at R = 20 m
    path_eval_stride: int = 5  # path distance evaluated every 5th step (0.5 s) and at the end
    path_cost_cap_m: float = 10.0  # distance to the path saturates (a lane and a half)
    # Path deviation outweighs goal progress per metre (like ROS' 32 vs 24), so the ego leaves
    # the path only for an obstacle.
    path_weight_per_m: float = 1.0
    goal_weight_per_m: float = 0.3
    speed_weight_per_mps: float = 0.5  # slowing by 2 m/s costs about 1 m of path deviation
    obstacle_weight: float = 2.0  # at zero clearance beyond the margin: 2 m of path deviation
    steer_change_weight_per_rad: float = 2.0  # 0.1 rad of steering change = 0.2 m of deviation
    # With check_time_s, a candidate that meets an obstacle after it costs this (3 m of path
    # deviation): more makes waiting behind a stopped car always win, less drives on at obstacles.
    late_contact_cost: float = 3.0
    # Kerbs (m from the path, see above; None: no bound); a body that crosses one is infeasible.
    # The right one lets the body overhang by 0.5 m, room to let a swerving oncoming car pass.
    road_right_m: float | None = 3.75
    road_left_m: float | None = 6.75
    # A start already too close to an obstacle or a kerb may get this much closer, so that
    # there is always a way out (the discs overhang the body by up to 0.4 m).
    escape_tolerance_m: float = 0.1

    def __post_init__(self) -> None:
        positive = ("sim_time_s", "dt_s", "window_s", "target_speed_mps", "max_lat_accel_mps2",
                    "clearance_scale_m", "lookahead_m", "path_spacing_m", "path_cost_cap_m")
        if not (isinstance(self.max_speed_ratio, (int, float)) and self.max_speed_ratio >= 1.0):
            raise ValueError(f"DWAConfig.max_speed_ratio must be a number >= 1, got {self.max_speed_ratio!r}")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"DWAConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("n_speed", "n_steer", "n_discs", "path_eval_stride"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"DWAConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("collision_margin_m", "path_weight_per_m", "goal_weight_per_m",
                     "speed_weight_per_mps", "obstacle_weight", "steer_change_weight_per_rad",
                     "late_contact_cost", "escape_tolerance_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"DWAConfig.{name} must be a finite number >= 0, got {value!r}")
        for name in ("road_right_m", "road_left_m"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"DWAConfig.{name} must be None or a finite number > 0, got {value!r}")
        if not 0.0 <= self.occupied_threshold < 1.0:
            raise ValueError(f"DWAConfig.occupied_threshold must lie in [0, 1), got {self.occupied_threshold!r}")
        if self.sim_time_s < self.dt_s:
            raise ValueError("DWAConfig.sim_time_s must be >= dt_s")

    @property
    def n_steps(self) -> int:
        return max(1, int(round(self.sim_time_s / self.dt_s)))


@dataclass(frozen=True)
class DWAResult:
    """Outcome of one DWA call.

    trajectory: the chosen candidate (or the fallback), ``t_s = t0 + k dt``, in the grid frame,
      with its steering ``delta_rad``.
    v_target_mps, delta_target_rad: the chosen sample's targets (the commands it ramps to).
    samples: (S, 2) [v_target, delta_target] of every candidate.
    candidates: (S, T + 1, 4) simulated states; candidate_delta: (S, T + 1) steering.
    costs: (S,) total cost, +inf where infeasible; cost_terms: (S,) each, unweighted.
    feasible: (S,) bool; n_feasible; clearance_m: (S,) smallest disc clearance over the
      candidate (beyond the disc radius, before the margin).
    fallback: True when nothing was feasible and a fallback was returned (see
      ``plan_in_time``'s ``fallback``).
    """

    trajectory: Trajectory
    v_target_mps: float
    delta_target_rad: float
    samples: np.ndarray
    candidates: np.ndarray
    candidate_delta: np.ndarray
    costs: np.ndarray
    cost_terms: dict = field(repr=False)
    feasible: np.ndarray = field(repr=False)
    n_feasible: int = 0
    clearance_m: np.ndarray = field(default=None, repr=False)
    fallback: bool = False
    best_index: int = -1  # index into samples, -1 for the braking fallback


# -- footprint and obstacle field -----------------------------------------------------------------
def footprint_discs(limits: VehicleLimits, n_discs: int = 3) -> tuple[np.ndarray, float]:
    """Discs covering the body box: (n,) centre offsets along the heading from the rear axle (m)
    and their common radius (m). Disc i covers a length/n slice of the box, so its radius is
    the half-diagonal of a (length/n) x width rectangle."""
    n = int(n_discs)
    piece = limits.length_m / n
    offsets = limits.rear_m + piece * (np.arange(n) + 0.5)
    return offsets, math.hypot(piece / 2, limits.width_m / 2)


def obstacle_distance_field(grid: np.ndarray, spec: GridSpec, occupied_threshold: float = 0.5) -> np.ndarray:
    """(H, W) float32 distance (m) from each cell centre to the nearest occupied cell's edge.

    grid: (H, W) occupancy in {0, 1} or probabilities (occupied where > threshold; NaN counts as
    occupied). ``cv2.distanceTransform`` (exact L2) measures centre-to-centre distances; half a
    cell is subtracted so that the value is the distance to the occupied cell's near edge
    (occupied cells get -res / 2). With no occupied cell the field is the grid's diagonal.
    """
    g = np.asarray(grid)
    if g.shape != spec.shape:
        raise ValueError(f"grid must have shape {spec.shape}, got {g.shape}")
    return free_distance_field(g <= occupied_threshold, spec)  # NaN <= thr is False: occupied


def free_distance_field(free: np.ndarray, spec: GridSpec) -> np.ndarray:
    """``obstacle_distance_field`` of a boolean (H, W) free-cell mask (callers that threshold
    many grids at once skip the per-grid conversions)."""
    res = spec.resolution_m
    cap = spec.size_m * math.sqrt(2.0)
    if free.all():
        return np.full(spec.shape, cap, np.float32)
    d = cv2.distanceTransform(np.ascontiguousarray(free, dtype=np.bool_).view(np.uint8), cv2.DIST_L2,
                              cv2.DIST_MASK_PRECISE)
    d *= np.float32(res)
    d -= np.float32(res / 2)
    return np.minimum(d, np.float32(cap), out=d)


def frame_weights(frame_times_s: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each time in t_s (T,): frame indices (i0, i1) and weight w of frame i1, so that a
    quantity at t is ``(1 - w) f[i0] + w f[i1]``; times outside the frames hold the end frame."""
    ft = np.asarray(frame_times_s, dtype=np.float64).reshape(-1)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if len(ft) == 1:
        z = np.zeros(len(t), np.int64)
        return z, z, np.zeros(len(t))
    # np.minimum / np.maximum: np.clip's dispatch costs more than the work on T ~ 30 times.
    i1 = np.minimum(np.maximum(np.searchsorted(ft, t, side="right"), 1), len(ft) - 1)
    i0 = i1 - 1
    w = np.minimum(np.maximum((t - ft[i0]) / (ft[i1] - ft[i0]), 0.0), 1.0)
    return i0, i1, w


def sample_fields(fields: np.ndarray, spec: GridSpec, xy: np.ndarray, i0, i1, w) -> np.ndarray:
    """Bilinear lookup of the (F, H, W) float32 fields at ego-frame points xy (S, T, D, 2),
    blended in time between frames i0 and i1 (T,) with weight w (T,) of frame i1. Points
    outside the grid take the nearest border value. Returns (S, T, D)."""
    m = spec.ego_to_pixel()
    u = m[0, 1] * xy[..., 1] + m[0, 2]
    v = m[1, 0] * xy[..., 0] + m[1, 2]
    return np.moveaxis(sample_fields_px(fields, np.moveaxis(u, 1, -1), np.moveaxis(v, 1, -1), i0, i1, w), -1, 1)


def sample_fields_px(fields: np.ndarray, u: np.ndarray, v: np.ndarray, i0, i1, w) -> np.ndarray:
    """``sample_fields`` at continuous pixel coordinates u (column), v (row), both (..., T):
    time on the last axis, so that every elementwise step below runs along long rows (numpy
    is slow when the innermost axis is a handful of discs).

    The frames are stacked into one (F * H, W) image and each time step's row coordinate is
    offset into its frame, so one ``cv2.remap`` call does every lookup in both frames i0 and
    i1 (the two maps stacked, frame slot first); remap's interpolation weights resolve 1/32
    cell or finer (2.5 cm on the default grid). Coordinates are clamped into their own frame
    first, so a lookup never bleeds into the next one.
    """
    n_f, h, w_cells = fields.shape
    shape = u.shape
    stacked = np.ascontiguousarray(fields, dtype=np.float32).reshape(n_f * h, w_cells)
    w = np.asarray(w, dtype=np.float32)
    n_slots = 2 if (w > 0).any() else 1  # with every weight 0 frame i1 is never needed
    mu = np.empty((n_slots,) + shape, np.float32)
    mv = np.empty((n_slots,) + shape, np.float32)
    # Clamp (np.maximum / np.minimum: np.clip's Python-level dispatch costs more here).
    np.minimum(np.maximum(u, 0.0, out=mu[0], casting="unsafe"), w_cells - 1.0, out=mu[0])
    np.minimum(np.maximum(v, 0.0, out=mv[0], casting="unsafe"), h - 1.0, out=mv[0])
    if n_slots == 2:
        mu[1] = mu[0]
        np.add(mv[0], np.asarray(i1, dtype=np.float32) * h, out=mv[1])
    mv[0] += np.asarray(i0, dtype=np.float32) * h
    # remap is elementwise in its maps, so any 2-D view of them works; rows of a few thousand
    # points run ~2x faster than rows of T = 30 (remap needs fewer than 32767 columns).
    row = math.prod(shape[-2:])
    if row >= 32767:
        row = shape[-1]
    out = cv2.remap(stacked, mu.reshape(-1, row), mv.reshape(-1, row), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE).reshape((n_slots,) + shape)
    if n_slots == 1:
        return out[0]
    val0, val1 = out[0], out[1]
    val1 -= val0  # val0 + w (val1 - val0), in place
    val1 *= w
    val1 += val0
    return val1


# -- reference path -------------------------------------------------------------------------------
class ReferencePath(Polyline):
    """The planner's reference: a ``Polyline`` in the grid frame, resampled to ``spacing_m``,
    with the batched distance queries of the path cost. path_xy: (M, 2), M >= 1 finite points
    (non-finite rows and repeated points are dropped)."""

    def __init__(self, path_xy: np.ndarray, spacing_m: float = 2.0):
        pts = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            raise ValueError("the reference path needs at least one finite point")
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
        pts = pts[keep]
        super().__init__(resample(pts, spacing_m) if len(pts) > 1 else pts)
        seg = self.segments
        self._seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-18)
        self._seg_scaled = seg / self._seg_len2[:, None]  # projection parameter per unit offset

    def offset(self, lateral_m: float) -> "ReferencePath":
        """The path shifted ``lateral_m`` to its left (negative: right), along the normal at
        each point (the mean of the adjacent segments' directions), resampled as this one."""
        if len(self.segments) == 0 or lateral_m == 0.0:
            return self
        u = self.segments / self.segment_lengths[:, None]
        tangent = np.concatenate([u[:1], u[:-1] + u[1:], u[-1:]])
        tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
        spacing = self.length_m / max(len(self.segments), 1)
        return ReferencePath(self.points + lateral_m * normal, spacing)

    def _distances(self, p: np.ndarray, lo: int, hi: int, signed: bool,
                   point_lo: np.ndarray | None = None, point_hi: np.ndarray | None = None) -> np.ndarray:
        """Distances (N,) of points p (N, 2) to the segments between path points lo .. hi - 1,
        in float32 (see ``distance``); signed: negative on the right. ``point_lo``, ``point_hi``
        (N,): each point's own narrower range within it (the other segments are left out of its
        minimum).

        Every segment against every point in (M, N) arrays, points on the inner axis: numpy
        runs the elementwise steps along rows of N (~700 points per DWA call) instead of
        M (~25 segments), and the minimum over segments is an elementwise minimum of rows;
        temporaries are updated in place."""
        if len(self.segments) == 0:  # no direction: no side either
            return np.hypot(p[:, 0] - self.points[0, 0], p[:, 1] - self.points[0, 1])
        a, seg, sc = self.points[lo:hi - 1], self.segments[lo:hi - 1], self._seg_scaled[lo:hi - 1]
        # float32 runs the passes below ~1.6x faster; its error, ~1e-5 m at ego-frame
        # coordinates up to ~100 m, is below the float32 noise the obstacle cost already carries.
        px, py, a, seg, sc = (x.astype(np.float32) for x in (np.ascontiguousarray(p[:, 0]),
                                                             np.ascontiguousarray(p[:, 1]), a, seg, sc))
        dx = px[None, :] - a[:, 0, None]  # (M, N) offsets from each segment's start
        dy = py[None, :] - a[:, 1, None]
        t = dx * sc[:, 0, None]  # t = clip(offset . seg / |seg|^2, 0, 1): the closest point's fraction
        t += dy * sc[:, 1, None]
        np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)  # clip to the segment
        dx -= t * seg[:, 0, None]  # offsets from each segment's closest point
        dy -= t * seg[:, 1, None]
        if signed:  # left of the segment's direction is positive
            side = seg[:, 0, None] * dy - seg[:, 1, None] * dx
        dx *= dx
        dy *= dy
        dx += dy  # squared distances
        if point_lo is not None:
            rows = np.arange(lo, hi - 1)[:, None]
            dx[(rows < point_lo[None, :]) | (rows >= point_hi[None, :] - 1)] = np.inf
        if signed:
            j = np.argmin(dx, axis=0)
            cols = np.arange(len(p))
            d = np.sqrt(dx[j, cols]).astype(np.float64)
            return np.where(side[j, cols] < 0, -d, d)
        return np.sqrt(dx.min(axis=0)).astype(np.float64)

    def _window(self, s_lo_m: float, s_hi_m: float) -> tuple[int, int]:
        """The range [lo, hi) of path points whose segments cover arc lengths [s_lo, s_hi]; all
        of them when that range holds no segment."""
        n = len(self.s)
        lo = max(0, int(np.searchsorted(self.s, s_lo_m, side="right")) - 1)
        hi = min(n, int(np.searchsorted(self.s, s_hi_m, side="left")) + 1)
        return (0, n) if hi - lo < 2 else (lo, hi)

    def distance(self, xy: np.ndarray, s_lo_m: float = -np.inf, s_hi_m: float = np.inf, *,
                 signed: bool = False) -> np.ndarray:
        """Distance (m) of points xy (..., 2) to the part of the path with arc length in
        [s_lo, s_hi] (the part a plan can reach; points far from it get a larger distance, which
        the cost saturates anyway). Returns (...), computed in float32 (~1e-5 m).
        signed: negative on the right of the path's direction (a one-point path has no side)."""
        p = np.asarray(xy, dtype=np.float64)
        lo, hi = self._window(s_lo_m, s_hi_m)
        return self._distances(p.reshape(-1, 2), lo, hi, signed).reshape(p.shape[:-1])

    def distance_grouped(self, xy: np.ndarray, counts, s_lo_m, s_hi_m, *, signed: bool = False) -> np.ndarray:
        """``distance`` for consecutive groups of rows, each against its own arc-length window,
        in one pass: xy (N, P, 2), the first counts[0] rows in [s_lo_m[0], s_hi_m[0]], and so
        on. Returns (N, P), equal to one ``distance`` call per group."""
        p = np.asarray(xy, dtype=np.float64)
        windows = [self._window(a, b) for a, b in zip(s_lo_m, s_hi_m)]
        lo, hi = min(w[0] for w in windows), max(w[1] for w in windows)
        point_lo = point_hi = None
        if any(w != (lo, hi) for w in windows):
            per_point = math.prod(p.shape[1:-1])
            point_lo = np.repeat([w[0] for w in windows], np.asarray(counts) * per_point)
            point_hi = np.repeat([w[1] for w in windows], np.asarray(counts) * per_point)
        return self._distances(p.reshape(-1, 2), lo, hi, signed, point_lo, point_hi).reshape(p.shape[:-1])


@dataclass(frozen=True)
class StatePrior:
    """Soft targets for the temporal planner: be near ``xy`` (J, 2) at times ``t_s`` (J,)
    (relative to the planning time). Cost: ``weight_per_m`` times the mean distance over the
    targets that fall within a candidate's simulated time span (0 if none do)."""

    t_s: np.ndarray
    xy: np.ndarray
    weight_per_m: float


# -- the planner ----------------------------------------------------------------------------------
class DWAPlanner:
    """Dynamic Window Approach on an ego-centred occupancy grid (see the module docstring)."""

    def __init__(self, config: DWAConfig | None = None, limits: VehicleLimits | None = None,
                 grid_spec: GridSpec | None = None):
        self.config = config or DWAConfig()
        self.limits = limits or VehicleLimits()
        self.grid_spec = grid_spec or GridSpec()
        self.disc_offsets_m, self.disc_radius_m = footprint_discs(self.limits, self.config.n_discs)
        cfg, lim = self.config, self.limits
        self._t_rel = np.arange(cfg.n_steps + 1) * cfg.dt_s
        # Per-call constants, computed once: the steering ramp's reach at the step boundaries
        # and mid-steps, the steps where the path distance is evaluated, the steering fractions.
        self._steer_reach = lim.max_steer_rate_radps * np.concatenate([self._t_rel, self._t_rel[:-1] + cfg.dt_s / 2])
        n_t = cfg.n_steps
        self._path_idx = np.unique(np.r_[np.arange(cfg.path_eval_stride, n_t + 1, cfg.path_eval_stride), n_t])
        self._steer_frac = np.linspace(0.0, 1.0, cfg.n_steer) if cfg.n_steer > 1 else np.array([0.5])
        self._ego_to_pixel = self.grid_spec.ego_to_pixel()

    # -- public API ----------------------------------------------------------------------------
    def distance_field(self, grid: np.ndarray, occupied_threshold: float | None = None) -> np.ndarray:
        """(H, W) obstacle distance field of one grid (see ``obstacle_distance_field``)."""
        thr = self.config.occupied_threshold if occupied_threshold is None else occupied_threshold
        return obstacle_distance_field(grid, self.grid_spec, thr)

    def plan(self, state, grid: np.ndarray, path_xy, *, delta_rad: float = 0.0,
             target_speed_mps: float | None = None, left_kerb_m: float | None = None) -> DWAResult:
        """Plan on one grid.

        state: the current speed v (m/s), the ego then starting at the grid frame's origin
          heading +x, or a start state (4,) [x, y, v, phi] in the grid frame.
        grid: (H, W) occupancy ({0, 1} or probabilities) in the frame of ``grid_spec``.
        path_xy: (M, 2) reference polyline in the grid frame (or a ``ReferencePath``).
        delta_rad: the current steering angle; target_speed_mps: overrides the config's.
        left_kerb_m: a left kerb (m left of the path) closer than ``road_left_m``, for this call:
          the pass decision's lane keeping (``planning.overtake``); None: ``road_left_m``.
        """
        field_ = self.distance_field(grid)[None]
        return self.plan_in_time(state, field_, np.zeros(1), path_xy, delta_rad=delta_rad,
                                 target_speed_mps=target_speed_mps, left_kerb_m=left_kerb_m)

    def plan_in_time(self, state, obstacle_distance: np.ndarray, frame_times_s, path_xy, *,
                     delta_rad: float = 0.0, t0_s: float = 0.0, target_speed_mps: float | None = None,
                     prior: StatePrior | tuple[StatePrior, ...] | None = None, fallback: str = "brake",
                     check_time_s: float | None = None, left_kerb_m: float | None = None) -> DWAResult:
        """Plan against a time-varying obstacle field (space-time checking).

        obstacle_distance: (F, H, W) distance fields (m, ``obstacle_distance_field``) at
          ``frame_times_s`` (F,) increasing, seconds relative to the planning time.
        t0_s: the time of ``state``: candidate state k is checked against the field at
          ``t0_s + k dt_s``, interpolated linearly between the two nearest frames (held
          beyond the last). Other arguments as in ``plan``.
        fallback: what to return when no candidate is feasible: ``"brake"`` (the classic DWA:
          brake at the limit, steering held) or ``"latest"`` (of the candidates, braking ones
          included, whose first violation of the margin comes latest, within one step, the
          slowest there; then the cheapest): against a moving obstacle the held-steering stop
          is often not the latest contact.
        check_time_s: a candidate is feasible if it keeps the margin over its first
          ``check_time_s`` (default: all of ``sim_time_s``); a later contact adds
          ``late_contact_cost``. For a caller that plans a continuation from the candidate's state at
          or before that time (the temporal planner's chained steps).
        """
        return self.plan_batch([state], obstacle_distance, frame_times_s, [path_xy], delta_rad=[delta_rad],
                               t0_s=t0_s, target_speed_mps=target_speed_mps, prior=prior, fallback=fallback,
                               check_time_s=check_time_s,
                               left_kerb_m=None if left_kerb_m is None else [left_kerb_m])[0]

    def plan_batch(self, states, obstacle_distance: np.ndarray, frame_times_s, paths, *, delta_rad,
                   t0_s: float = 0.0, target_speed_mps: float | None = None,
                   prior: StatePrior | tuple[StatePrior, ...] | None = None,
                   fallback: str = "brake", check_time_s: float | None = None,
                   left_kerb_m=None) -> list[DWAResult]:
        """``plan_in_time`` from B starts at once: ``states[b]`` with steering ``delta_rad[b]`` on
        ``paths[b]``, all against the same fields at the same time with the same options.

        Returns the B results that B ``plan_in_time`` calls return, candidate for candidate: the
        candidates of all starts go through every step together (a call on ~100 candidates spends
        about half its time on numpy's per-operation overhead, paid once per batch), one path
        lookup runs per distinct path, and the choice per start. The temporal planner steps its
        alternative chains this way. left_kerb_m: None, or (B,) each start's left kerb (m left of
        its path; ``plan``).
        """
        if fallback not in ("brake", "latest"):
            raise ValueError(f"fallback must be 'brake' or 'latest', got {fallback!r}")
        cfg, lim = self.config, self.limits
        n_b = len(states)
        lefts = [cfg.road_left_m] * n_b
        if left_kerb_m is not None:
            if len(left_kerb_m) != n_b or not all(math.isfinite(float(k)) for k in left_kerb_m):
                raise ValueError(f"left_kerb_m must be {n_b} finite offsets (m), got {left_kerb_m!r}")
            lefts = [float(k) if cfg.road_left_m is None else min(float(k), cfg.road_left_m) for k in left_kerb_m]
        if n_b == 0 or len(paths) != n_b or len(delta_rad) != n_b:
            raise ValueError(f"plan_batch needs as many paths and steering angles as states (>= 1), got "
                             f"{n_b} states, {len(paths)} paths, {len(delta_rad)} steering angles")
        starts = np.stack([self._start(s) for s in states])  # (B, 4)
        fields = np.asarray(obstacle_distance, dtype=np.float32)
        if fields.ndim == 2:
            fields = fields[None]
        ft = np.asarray(frame_times_s, dtype=np.float64).reshape(-1)
        if fields.ndim != 3 or fields.shape[1:] != self.grid_spec.shape or len(ft) != len(fields):
            raise ValueError(f"obstacle_distance must be (F, {self.grid_spec.shape[0]}, "
                             f"{self.grid_spec.shape[1]}) with F = len(frame_times_s), got "
                             f"{fields.shape} and {ft.shape}")
        if (ft[1:] <= ft[:-1]).any() or not np.isfinite(ft).all():
            raise ValueError("frame_times_s must be finite and strictly increasing")
        paths = [p if isinstance(p, ReferencePath) else ReferencePath(p, cfg.path_spacing_m) for p in paths]
        # the starts on each distinct path (the starts of a temporal step share theirs)
        by_path = [(path, [b for b, p in enumerate(paths) if p is path])
                   for path in {id(p): p for p in paths}.values()]
        # Scalar clamps in plain Python (np.clip on a scalar costs ~5 us); NaN steering -> 0,
        # +-inf -> the limit, as np.clip(np.nan_to_num(.)) would.
        delta0 = [0.0 if math.isnan(float(d)) else min(max(float(d), -lim.max_steer_rad), lim.max_steer_rad)
                  for d in delta_rad]
        v_pref = float(cfg.target_speed_mps if target_speed_mps is None else target_speed_mps)
        v_pref = min(max(v_pref, lim.min_speed_mps), lim.max_speed_mps)

        # Each start's window, its fallback sample last; candidates of all starts in one array.
        per_start = [np.concatenate([self._window(starts[b, 2], delta0[b], v_pref), [[lim.min_speed_mps, delta0[b]]]])
                     for b in range(n_b)]
        counts = np.array([len(x) for x in per_start])
        bounds = np.concatenate([[0], np.cumsum(counts)])
        samples = np.concatenate(per_start) if n_b > 1 else per_start[0]
        group = np.repeat(np.arange(n_b), counts)
        z0 = starts[0] if n_b == 1 else starts[group]
        d0 = np.asarray(delta0)[group]  # (S,)
        states_, deltas = self._simulate(z0, d0, samples)
        clear_t = self._clearance(states_, fields, ft, t0_s)  # (S, T)
        min_clear = clear_t.min(axis=1)
        margins = self.feasible_margin(starts, fields, ft, t0_s)  # (B,)
        margin = margins[group]
        if check_time_s is None:
            feasible = min_clear >= margin
        else:
            n_check = min(max(int(round(check_time_s / cfg.dt_s)), 1), clear_t.shape[1])
            feasible = clear_t[:, :n_check].min(axis=1) >= margin
        terms, lateral = self._cost_terms(starts, counts, d0, samples, states_, by_path, v_pref, min_clear,
                                          t0_s, prior)
        late = min_clear < margin  # meets an obstacle (only used with check_time_s)
        if cfg.road_right_m is not None or any(k is not None for k in lefts):
            off = self._off_road(paths, by_path, starts, group, lateral, lefts)  # (S, checked steps), like a contact
            if check_time_s is None:
                feasible = feasible & ~off.any(axis=1)
            else:
                feasible = feasible & ~off[:, self._path_idx <= n_check].any(axis=1)
                late = late | off.any(axis=1)
        weights = {"path": cfg.path_weight_per_m, "goal": cfg.goal_weight_per_m,
                   "speed": cfg.speed_weight_per_mps, "obstacle": cfg.obstacle_weight,
                   "steer": cfg.steer_change_weight_per_rad,
                   "prior": 1.0}  # the priors' term carries their own weights
        total = sum(weights[k] * terms[k] for k in terms)
        if check_time_s is not None:
            total = total + cfg.late_contact_cost * late
        return [self._choose(slice(bounds[b], bounds[b + 1]), t0_s, fallback, samples, states_, deltas, terms,
                             total, feasible, clear_t, min_clear, margins[b]) for b in range(n_b)]

    def _choose(self, rows: slice, t0_s: float, fallback: str, samples, states, deltas, terms, total, feasible,
                clear_t, min_clear, margin: float) -> DWAResult:
        """One start's result from its candidates ``rows`` of the batch (the last is its fallback)."""
        samples, states, deltas, total = samples[rows], states[rows], deltas[rows], total[rows]
        n = len(samples) - 1  # the real samples; the last row is the fallback
        feasible_s = feasible[rows][:n]
        costs = np.where(feasible_s, total[:n], np.inf)
        is_fallback = not feasible_s.any()
        best = int(np.argmin(costs)) if not is_fallback else n
        if is_fallback and fallback == "latest":
            first_hit = np.argmax(clear_t[rows] < margin, axis=1)  # (S,) step index
            # Within one step of the latest contact, the slowest at its contact (head-on, the
            # contact time hardly depends on the ego's choice, its speed does), then the cheapest.
            near = np.flatnonzero(first_hit >= first_hit.max() - 1)
            v_hit = states[near, first_hit[near] + 1, 2]
            best = int(near[np.lexsort((total[near], np.round(v_hit, 3)))[0]])
        traj = Trajectory(t0_s + self._t_rel, states[best], deltas[best], "ego")
        return DWAResult(trajectory=traj, v_target_mps=float(samples[best, 0]),
                         delta_target_rad=float(samples[best, 1]), samples=samples[:n],
                         candidates=states[:n], candidate_delta=deltas[:n], costs=costs,
                         cost_terms={k: v[rows][:n] for k, v in terms.items()}, feasible=feasible_s,
                         n_feasible=int(feasible_s.sum()), clearance_m=min_clear[rows][:n],
                         fallback=bool(is_fallback), best_index=best if best < n else -1)

    # -- steps ----------------------------------------------------------------------------------
    def _start(self, state) -> np.ndarray:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape == (1,):
            s = np.array([0.0, 0.0, s[0], 0.0])
        if s.shape != (4,) or not np.isfinite(s).all():
            raise ValueError(f"state must be a speed or a finite [x, y, v, phi], got {state!r}")
        return s

    def _window(self, v0: float, delta0: float, v_pref: float) -> np.ndarray:
        """(S, 2) [v_target, delta_target] samples of the dynamic window."""
        cfg, lim = self.config, self.limits
        tw = cfg.window_s
        v0 = float(v0)  # finite (checked by _start); plain-Python clamps, as in plan_in_time
        v_lo = min(max(v0 - lim.max_decel_mps2 * tw, lim.min_speed_mps), lim.max_speed_mps)
        v_hi = min(max(v0 + lim.max_accel_mps2 * tw, lim.min_speed_mps), lim.max_speed_mps)
        # clipped after sampling, so that the samples below the cap (the current speed among
        # them) stay where the window puts them
        v_cap = max(cfg.max_speed_ratio * v_pref, v0)
        speeds = np.minimum(np.linspace(v_lo, v_hi, cfg.n_speed), v_cap)
        if cfg.include_stop:
            speeds = np.concatenate([speeds, [lim.min_speed_mps]])
        speeds = np.unique(speeds)
        # Lateral acceleration bound at the larger of the current and the target speed: the
        # steering ramps while the speed does, so the bound must hold at both ends.
        v_lat = np.maximum(speeds, max(v0, 0.0))
        d_lat = np.arctan(cfg.max_lat_accel_mps2 * lim.wheelbase_m / np.maximum(v_lat, 1e-6) ** 2)
        d_lat = np.minimum(d_lat, lim.max_steer_rad)
        reach = lim.max_steer_rate_radps * tw
        lo = np.maximum(-d_lat, delta0 - reach)
        hi = np.minimum(d_lat, delta0 + reach)
        empty = lo > hi  # current steering beyond the lateral bound: steer back toward it
        if empty.any():  # rare; skipping the np.where's otherwise changes nothing
            nearest = np.minimum(np.maximum(delta0, -d_lat), d_lat)  # np.clip, at half the cost
            lo = np.where(empty, nearest, lo)
            hi = np.where(empty, nearest, hi)
        frac = self._steer_frac
        out = np.empty((len(speeds) * len(frac), 2))
        out[:, 0] = np.repeat(speeds, len(frac))
        out[:, 1] = (lo[:, None] + (hi - lo)[:, None] * frac[None, :]).reshape(-1)
        return out

    def _simulate(self, start: np.ndarray, delta0, samples: np.ndarray):
        """Roll out every sample: (S, T + 1, 4) states and (S, T + 1) steering. start: (4,),
        or (S, 4) one per sample; delta0: the steering at the start, a float or (S,)."""
        lim, t = self.limits, self._t_rel
        v, dist = ramp(start[..., 2], samples[:, 0], t, lim.max_accel_mps2, lim.max_decel_mps2)
        # Steering at the step boundaries and at mid-step, in one go. Its rate limit is the same
        # both ways, so ``ramp`` reduces to clamping the change to +- rate * t (no integral
        # needed): 3 array operations instead of ~12.
        reach = self._steer_reach
        delta0 = np.asarray(delta0, dtype=np.float64)[..., None]
        both = np.maximum(samples[:, 1, None] - delta0, -reach)
        np.minimum(both, reach, out=both)
        both += delta0
        delta, delta_mid = both[:, :len(t)], both[:, len(t):]
        ds = dist[:, 1:] - dist[:, :-1]  # = np.diff, without its Python-level wrapper
        kappa = np.tan(delta_mid) / lim.wheelbase_m  # mid-step curvature of the steering ramp
        return arc_rollout(start, ds, kappa, v), delta

    def _min_clearance(self, states: np.ndarray, fields: np.ndarray, ft: np.ndarray, t0_s: float) -> np.ndarray:
        """(S,) smallest disc clearance (distance to obstacles minus the disc radius) over steps
        1..T (the start state cannot be changed)."""
        return self._clearance(states, fields, ft, t0_s).min(axis=1)

    def feasible_margin(self, start: np.ndarray, fields: np.ndarray, ft: np.ndarray, t0_s: float):
        """The clearance a candidate from ``start`` must keep: ``collision_margin_m``, or from a
        start already inside it, the start's clearance less ``escape_tolerance_m``. start (4,):
        a float; (B, 4): (B,) margins."""
        cfg = self.config
        start_clear = self._start_clearance(start, fields, ft, t0_s)
        margin = np.where(start_clear < cfg.collision_margin_m,  # already too close: "no closer"
                          start_clear - cfg.escape_tolerance_m, cfg.collision_margin_m)
        return float(margin) if margin.ndim == 0 else margin

    def _start_clearance(self, start: np.ndarray, fields: np.ndarray, ft: np.ndarray, t0_s: float):
        """Smallest disc clearance of the start pose (4,) (a float) or poses (B, 4) ((B,)),
        against the field at t0_s."""
        s = np.asarray(start, dtype=np.float64)
        poses = s.reshape(-1, 4)
        i0, i1, w = frame_weights(ft, np.array([t0_s]))
        heading = np.array([[math.cos(p), math.sin(p)] for p in poses[:, 3]])  # (B, 2)
        xy = poses[:, None, :2] + self.disc_offsets_m[None, :, None] * heading[:, None, :]  # (B, D, 2)
        d = sample_fields(fields, self.grid_spec, xy[:, None], i0, i1, w)  # (B, 1, D)
        clear = d.reshape(len(poses), -1).min(axis=1) - self.disc_radius_m
        return float(clear[0]) if s.ndim == 1 else clear

    def _clearance(self, states: np.ndarray, fields: np.ndarray, ft: np.ndarray, t0_s: float) -> np.ndarray:
        """(S, T) smallest disc clearance at each of steps 1..T of candidates from ``t0_s``."""
        return self.clearance_at(states[:, 1:], t0_s + self._t_rel[1:], fields, ft)

    def clearance_at(self, states: np.ndarray, t_s: np.ndarray, fields: np.ndarray, ft: np.ndarray) -> np.ndarray:
        """(S, N) smallest disc clearance of the poses ``states`` (S, N, 4) at the times ``t_s`` (N,),
        against the obstacle fields ``fields`` at the times ``ft`` (interpolated between frames).

        The disc centres go straight to pixel coordinates: u = m01 (y + sin(phi) off) + m02,
        v = m10 (x + cos(phi) off) + m12. The heading's cos / sin are taken in float32 (about
        10x faster than float64 here): the lookup coordinates are float32 anyway (1e-4 cell
        steps at the ~1400 rows of the stacked frames), far coarser than the 1e-7 rad of
        float32 phi times a 3.5 m offset. Clearances agree with a float64 evaluation to ~1e-4 m.
        """
        phi = states[..., 3].astype(np.float32)
        m = self._ego_to_pixel
        u_axle = (m[0, 1] * states[..., 1] + m[0, 2]).astype(np.float32)  # (S, N)
        v_axle = (m[1, 0] * states[..., 0] + m[1, 2]).astype(np.float32)
        u_step = np.float32(m[0, 1]) * np.sin(phi)  # pixels per metre of offset along the heading
        v_step = np.float32(m[1, 0]) * np.cos(phi)
        # (D, S, N): discs first, time last (see sample_fields_px).
        off = self.disc_offsets_m.astype(np.float32)[:, None, None]
        u = off * u_step
        u += u_axle
        v = off * v_step
        v += v_axle
        i0, i1, w = frame_weights(ft, t_s)
        d = sample_fields_px(fields, u, v, i0, i1, w)  # (D, S, N)
        return np.minimum.reduce(d, axis=0) - self.disc_radius_m

    def _off_road(self, paths: list[ReferencePath], by_path: list, starts: np.ndarray, group: np.ndarray,
                  lateral: np.ndarray, lefts: list[float | None]) -> np.ndarray:
        """(S, steps) True where the body is beyond a kerb at a path-cost step (``lateral``: the
        signed offsets there; candidate i starts at ``starts[group[i]]`` on ``paths[group[i]]``;
        ``by_path``: each distinct path with the indices of its starts; ``lefts``: each start's
        left kerb, None for none).
        A start within reach of a kerb or beyond it moves that kerb out
        to the start, less ``escape_tolerance_m`` and less the excursion a forward turn back
        needs, ``R_min (1 - cos psi)`` for a heading ``psi`` outward from the path's direction:
        with only the tolerance, a car stopped on the shoulder heading outward has nothing
        feasible but standing still (every way back first moves the body a little further out)."""
        cfg, lim = self.config, self.limits
        hw = 0.5 * lim.width_m
        r_min = lim.wheelbase_m / math.tan(lim.max_steer_rad)
        lat = np.empty(len(starts))  # each start's signed offset from its path
        for path, mine in by_path:
            lat[mine] = path.distance(starts[mine, :2], signed=True)
        right, left = [], []  # each start's kerb lines for the body's edges
        for path, start, lat0, kerb_left in zip(paths, starts, lat.tolist(), lefts):
            out_right, out_left = cfg.escape_tolerance_m, cfg.escape_tolerance_m
            # The excursion is at most r_min: further inside the road it cannot move a kerb, and
            # the heading is not needed (most calls).
            near = ((cfg.road_right_m is not None and lat0 - hw - out_right - r_min < -cfg.road_right_m)
                    or (kerb_left is not None and lat0 + hw + out_left + r_min > kerb_left))
            if near and len(path.s) > 1:
                s0 = path.project(start[:2]).s_m
                tangent = path.point_at(s0 + 1.0) - path.point_at(s0 - 1.0)
                rel = float(wrap_angle(start[3] - math.atan2(tangent[1], tangent[0])))
                out_right += r_min * (1.0 - math.cos(min(max(-rel, 0.0), math.pi / 2)))
                out_left += r_min * (1.0 - math.cos(min(max(rel, 0.0), math.pi / 2)))
            if cfg.road_right_m is not None:
                right.append(min(-cfg.road_right_m, lat0 - hw - out_right))
            left.append(math.inf if kerb_left is None else max(kerb_left, lat0 + hw + out_left))
        off = np.zeros(lateral.shape, bool)
        if cfg.road_right_m is not None:
            off |= lateral - hw < np.asarray(right)[group][:, None]
        if any(k is not None for k in lefts):
            off |= lateral + hw > np.asarray(left)[group][:, None]
        return off

    def _cost_terms(self, starts: np.ndarray, counts: np.ndarray, delta0: np.ndarray, samples: np.ndarray,
                    states: np.ndarray, by_path: list, v_pref: float, min_clear: np.ndarray,
                    t0_s: float, prior: StatePrior | tuple[StatePrior, ...] | None) -> tuple[dict, np.ndarray]:
        """Each candidate's unweighted cost terms, (S,) each, and its signed path offsets at the
        path-cost steps (S, steps). The candidates come in groups of ``counts[b]``, from
        ``starts[b]``; ``by_path``: each distinct path with the indices of its starts; delta0
        (S,) is each one's starting steering."""
        cfg = self.config
        n_t = states.shape[1] - 1
        idx = self._path_idx
        bounds = np.concatenate([[0], np.cumsum(counts)])
        s0 = np.empty(len(starts))
        for path, mine in by_path:
            s0[mine] = path.arc_lengths(starts[mine, :2])
        top = np.maximum.reduceat(samples[:, 0], bounds[:-1])  # each start's fastest target
        reach = np.maximum(starts[:, 2], top) * cfg.sim_time_s + 2 * cfg.path_spacing_m
        # The ego drives forward: the path behind the start and beyond its reach is irrelevant.
        lateral = np.empty((len(samples), len(idx)))
        goal = np.empty((len(samples), 2))
        for path, mine in by_path:
            rows = np.concatenate([np.arange(bounds[b], bounds[b + 1]) for b in mine]) if len(by_path) > 1 \
                else slice(None)
            lateral[rows] = path.distance_grouped(states[rows][:, idx, :2], counts[mine],
                                                  s0[mine] - 2 * cfg.path_spacing_m, s0[mine] + reach[mine],
                                                  signed=True)
            goal[rows] = np.repeat(path.point_at(s0[mine] + cfg.lookahead_m).reshape(-1, 2), counts[mine], axis=0)
        d_path = np.abs(lateral)
        end = states[:, -1, :2]
        terms = {
            # Means as sum / n (what ndarray.mean computes, without its Python-level wrapper).
            "path": np.minimum(d_path, cfg.path_cost_cap_m).sum(axis=1) / d_path.shape[1],
            "goal": np.hypot(end[:, 0] - goal[:, 0], end[:, 1] - goal[:, 1]),
            "speed": np.abs(states[:, :, 2] - v_pref).sum(axis=1) / states.shape[1],
            "obstacle": np.minimum(np.maximum(
                1.0 - (min_clear - cfg.collision_margin_m) / cfg.clearance_scale_m, 0.0), 1.0),
            "steer": np.abs(samples[:, 1] - delta0),
        }
        if prior is not None:
            terms["prior"] = np.zeros(len(samples))
            for one in (prior if isinstance(prior, tuple) else (prior,)):
                tp = np.asarray(one.t_s, dtype=np.float64).reshape(-1)
                xy = np.asarray(one.xy, dtype=np.float64).reshape(-1, 2)
                k = np.round((tp - t0_s) / cfg.dt_s)
                use = (k >= 0) & (k <= n_t) & np.all(np.isfinite(xy), axis=1)
                if use.any():
                    k = k[use].astype(np.int64)
                    d = np.hypot(states[:, k, 0] - xy[use, 0], states[:, k, 1] - xy[use, 1])
                    terms["prior"] = terms["prior"] + one.weight_per_m * d.sum(axis=1) / d.shape[1]
        return terms, lateral
