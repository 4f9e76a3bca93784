"""The pass decision: when the ego leaves its lane to overtake a slow leader, when it comes back,
and when it gives up.

It reads only what the ego perceives: the observed grids of the memory, the predictor's grids,
and the route. Everything is measured along the route in the ego frame at t: a station ``r`` is
arc length from the ego's rear axle (positive ahead), a lateral offset is positive left.

``lane_view`` samples two lanes of the grids on a raster of stations x lateral offsets:

- its own lane (the route +- 1.2 m): the leader is the nearest occupied station ahead of the
  ego's front in the newest observed frame; its speed is how far that station moved between the
  oldest and the newest observed frame (both in the ego frame at t, where static things stay put);
- the passing lane (``lane_offset_m`` left of the route): a station is *blocked* where it is
  occupied in the newest observed frame, or a car's width of it (two adjacent lateral samples)
  in a predicted frame of the first ``predicted_horizon_s`` (one predicted sample is the
  leader's edge extrapolated askew, not a car), and *hidden* where a car could be there
  unseen: outside the grid, or where no lidar ray of this scan ran through the cars' height
  band (``seen_points``: beyond the 50 m range, in the side wedges the perception drops, or in
  the shadow of a car; again two adjacent lateral samples).

``decide`` runs the phases (``PHASES``)::

    following --start--> pulling_out --in the lane--> passing --leader passed--> returning
         ^                    |                          |                           |
         |                    +--------- blocked --------+--> aborted               |
         +-------------- back within in_lane_tolerance_m of the route --------------+

- start: a leader, seen ahead for ``min_follow_s``, within ``trigger_gap_m``, slower than
  ``slow_ratio`` of the reference speed and ``min_speed_gain_mps`` below it, and the ego
  following it: in its lane, at most ``settle_speed_mps`` faster (a pass begun while still
  closing in at speed cannot fall back); the passing lane free and visible ``clear_ahead_m``
  ahead of the ego's front and free ``clear_behind_m`` behind its rear axle; route left for the
  pass; no abort in the last ``retry_after_s``;
- abort: anything blocked in the passing lane within ``clear_ahead_m`` ahead of the ego's rear
  (an oncoming car once it is seen, or where the predictor puts it), or a pass longer than
  ``max_pass_s``, unless cutting in ahead of the leader is sooner than falling back behind it
  (``committed``: both at constant relative acceleration, ahead at the car's full acceleration,
  behind braking at ``abort_decel_mps2``; never committed while the ego's front is short of the
  leader's rear); the ego heads back to its lane ``fall_back_speed_mps`` slower than the leader
  while beside it, at its speed behind it, and falls in behind it. Committed, it returns at
  once: the route is its reference and the planner cuts in ahead of the leader where it finds
  room, at the pass speed while still beside it;
- return: the leader (tracked along the route at its measured speed while it is beside or
  behind the ego; ``track_beside``: corrected by the ego's lane) ``return_gap_m`` behind the
  ego's rear, and the ego's lane free from there to ``return_gap_m`` ahead of its front.

The assumption about what the sensor cannot see (``unseen_speed_mps``):

- ``None`` (the default): the passing lane beyond the visible ``clear_ahead_m`` is taken as
  empty when the pass starts. A car that enters the view later is met by the abort: at a closing
  speed of 16-24 m/s, a car that appears at the lidar's 50 m leaves 2-3 s for it.
- a speed: a car may wait, unseen, just beyond the visible free stretch and come at this speed.
  The pass starts only if it ends (``pass_duration_s``) before such a car could arrive:
  ``visible free >= (reference speed + unseen_speed_mps) * duration``. With a 50 m lidar and
  the scenarios' slow leaders (3-5.5 m/s, passed at 8-12 m/s in 5-10 s) no pass qualifies:
  that is the price of driving on the worst case with this sensor.

The ego's phase is the planner's reference: the route shifted ``lane_offset_m`` left while pulling
out and passing, the route otherwise; its target speed is ``pass_speed_gain_mps`` above the
reference in those two phases and in a cut-in beside the leader, the leader's after an abort
(``fall_back_speed_mps`` less while beside it), the reference otherwise. With
``lane_keep_overhang_m`` set, the passing lane is not the planner's to use outside those two phases
(``left_kerb_m``): the body's left edge stays within that much of the centre line, so that a dodge
around the leader does not become a pass the decision never started. Off by default: behind the
leader the ego then sees less of the passing lane (the leader's shadow), and the pass may never
start (docs/experiments/2026-12-20-pass-decision.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from sim_pybullet.layout import LANE_WIDTH_M
from sim_pybullet.state import VehicleLimits

from ..perception.grid import GridSpec
from .dwa import ReferencePath
from .reach import reachable

PHASES = ("following", "pulling_out", "passing", "returning", "aborted")
OWN_LANE_SAMPLES_M = (-1.2, -0.6, 0.0, 0.6, 1.2)  # lateral offsets of the ego's lane sampled (m)
# lateral offsets sampled in the passing lane, from its centre (m): a car there covers all four,
# the leader's blur (its edge is 1.16 m from the route) none
PASSING_LANE_SAMPLES_M = (-0.9, -0.3, 0.3, 0.9)
STATION_STEP_M = 0.4  # half a grid cell
LEADER_MATCH_M = 4.0  # a car ahead within this of where the tracked leader should be is the leader
ONCOMING_SPEED_MPS = 1.0  # a car in the ego's lane coming toward it faster than this is no leader
LEADER_SPEED_GAIN = 0.3  # weight of a new speed measurement of the same leader (per tick)
# (position, speed) gains per tick of the leader's track beside the ego: its rear is measured
# to a half cell (0.4 m), so one step moves the speed estimate by 0.04 * 0.4 / 0.1 = 0.16 m/s
BESIDE_GAINS = (0.3, 0.04)


@dataclass(frozen=True)
class OvertakeConfig:
    """The pass decision (module docstring). Lengths in m along the route, speeds in m/s."""

    enabled: bool = False
    lane_offset_m: float = LANE_WIDTH_M  # the passing lane's centre, left of the route
    slow_ratio: float = 0.7
    min_speed_gain_mps: float = 2.0
    trigger_gap_m: float = 30.0  # leader's rear at most this far ahead of the ego's front
    clear_ahead_m: float = 40.0  # within the perception's 50 m from the rear axle (46 m from the front)
    clear_behind_m: float = 15.0
    return_gap_m: float = 4.0
    max_pass_s: float = 15.0
    retry_after_s: float = 1.0
    min_follow_s: float = 1.5  # the leader seen ahead this long (a car crossing the lane is not one)
    settle_speed_mps: float = 1.5  # a pass starts from following: at most this much faster than the leader
    abort_decel_mps2: float = 3.0  # the braking an abort may ask for to fall back behind the leader
    urgent_return_gap_m: float = 1.0  # the gap a cut-in ahead of the leader needs (``committed``)
    lane_change_s: float = 2.5  # each of the two lane changes, in pass_duration_s
    in_lane_tolerance_m: float = 0.5
    # How long the passing lane must stay blocked without a break before the pass gives way (s):
    # 0.1 filters const_vel's one-frame phantoms but, over 20 overtakes, costs it 4 collisions.
    conflict_confirm_s: float = 0.0
    # The predicted frames the passing lane is judged on: an oncoming car the lidar shows at 50 m
    # is within clear_ahead_m in them; later ones carry the predictor's drift (constant velocity
    # moves the leader's cells sideways when the pull-out shows its flank).
    predicted_horizon_s: float = 1.0
    # The temporal planner's reachability gate (TemporalConfig.reach_speed_mps) on the predicted
    # passing lane, with the passing lane and the grid's border as its only sources (``lane_view``).
    # Off: it ends the aborts on the network's phantoms, but the passes it lets go on collide more
    # (docs/experiments/2026-12-22-pass-reach-gate.md).
    reach_gate: bool = False
    unseen_speed_mps: float | None = None
    # Outside pulling_out and passing, how far the body's left edge may cross the centre line
    # (m; None: up to the DWA's left kerb). A 2.32 m car centred in the other 3.5 m lane leaves 0.59.
    lane_keep_overhang_m: float | None = None
    # How much faster than the reference the ego drives while pulling out and passing (m/s).
    pass_speed_gain_mps: float = 0.0
    # After an abort, how much slower than the leader the ego drives while its front is past the
    # leader's rear (m/s): at the leader's own speed it stays beside it.
    fall_back_speed_mps: float = 2.0
    # Beside or behind the ego, correct the carried-on leader by where the ego's lane shows its
    # rear (``track_leader``). Off: the leader is carried on at the speed measured ahead
    # (docs/experiments/2026-12-24-pass-fall-back.md).
    track_beside: bool = False

    def __post_init__(self) -> None:
        for name in ("lane_offset_m", "trigger_gap_m", "clear_ahead_m", "clear_behind_m", "max_pass_s",
                     "lane_change_s", "in_lane_tolerance_m", "abort_decel_mps2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"OvertakeConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("min_speed_gain_mps", "return_gap_m", "retry_after_s", "min_follow_s", "settle_speed_mps",
                     "urgent_return_gap_m", "predicted_horizon_s", "conflict_confirm_s", "pass_speed_gain_mps",
                     "fall_back_speed_mps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"OvertakeConfig.{name} must be a finite number >= 0, got {value!r}")
        if not 0.0 < self.slow_ratio <= 1.0:
            raise ValueError(f"OvertakeConfig.slow_ratio must lie in (0, 1], got {self.slow_ratio!r}")
        for name in ("reach_gate", "track_beside"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"OvertakeConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if self.unseen_speed_mps is not None and not (math.isfinite(self.unseen_speed_mps)
                                                      and self.unseen_speed_mps >= 0):
            raise ValueError(f"OvertakeConfig.unseen_speed_mps must be null or >= 0 m/s, got {self.unseen_speed_mps!r}")
        if self.lane_keep_overhang_m is not None and not (
                isinstance(self.lane_keep_overhang_m, (int, float)) and math.isfinite(self.lane_keep_overhang_m)):
            raise ValueError(f"OvertakeConfig.lane_keep_overhang_m must be null or a finite offset (m), "
                             f"got {self.lane_keep_overhang_m!r}")


@dataclass(frozen=True)
class LaneView:
    """What one tick perceives of the two lanes (module docstring).

    ego_s_m: the ego's rear axle along the route (the route's own arc length, which the caller
    keeps from tick to tick); ego_lateral_m: its offset from the route; ego_speed_mps: its
    speed. leader_gap_m: the leader's rear ahead of the ego's front (None: none in view);
    leader_speed_mps: its speed along the route, negative toward the ego (None: not measured).
    free_ahead_m: how far ahead of the ego's front the passing lane is neither blocked nor
    hidden; blocked_ahead_m: how far ahead of the ego's rear axle it is not blocked (both capped
    at the sampled reach); clear_behind: nothing blocked from ``clear_behind_m`` behind the rear
    axle to the front. own_lane_free: (S,) the ego's lane free at ``stations_m`` (S,) in the
    newest observed frame. route_left_m: route ahead of the rear axle."""

    ego_s_m: float
    ego_lateral_m: float
    ego_speed_mps: float
    leader_gap_m: float | None
    leader_speed_mps: float | None
    free_ahead_m: float
    blocked_ahead_m: float
    clear_behind: bool
    stations_m: np.ndarray
    own_lane_free: np.ndarray
    route_left_m: float


@dataclass(frozen=True)
class PassState:
    """The decision's memory across ticks. since_s: when the phase began; started_s: when the
    last pass began to pull out; retry_at_s: no pass starts before. The leader: its rear along
    the route (``LaneView.ego_s_m``'s arc length) when last seen ahead (leader_s_m, None: none
    tracked), its speed (leader_speed_mps), the time (leader_t_s), and since when it has been seen
    ahead without a break (leader_since_s). conflict_since_s: since when the passing lane has been
    blocked without a break during this pass (None: not blocked). completed, aborted: the
    episode's passes so far."""

    phase: str = "following"
    since_s: float = 0.0
    started_s: float = 0.0
    retry_at_s: float = -math.inf
    leader_s_m: float | None = None
    leader_speed_mps: float | None = None
    leader_t_s: float = 0.0
    leader_since_s: float | None = None
    conflict_since_s: float | None = None
    completed: int = 0
    aborted: int = 0

    def leader_at(self, t_s: float) -> float | None:
        """The tracked leader's rear at ``t_s``, carried on at its speed (None: none tracked)."""
        if self.leader_s_m is None:
            return None
        return self.leader_s_m + (self.leader_speed_mps or 0.0) * (t_s - self.leader_t_s)


def path_offset_m(state: PassState, config: OvertakeConfig) -> float:
    """Lateral shift of the reference the phase follows: the passing lane while pulling out and
    passing, the route (0) otherwise."""
    return config.lane_offset_m if state.phase in ("pulling_out", "passing") else 0.0


def left_kerb_m(state: PassState, config: OvertakeConfig) -> float | None:
    """The left kerb (m left of the route) the planner keeps the body within in this phase:
    ``lane_keep_overhang_m`` beyond the centre line outside pulling_out and passing; None (the
    DWA's own) while it uses the passing lane."""
    if state.phase in ("pulling_out", "passing") or config.lane_keep_overhang_m is None:
        return None
    return 0.5 * config.lane_offset_m + config.lane_keep_overhang_m


def _raster(path: ReferencePath, s0_m: float, stations_m: np.ndarray, laterals_m) -> np.ndarray:
    """(S, L, 2) ego-frame points at ``s0 + stations`` along ``path``, offset ``laterals`` left."""
    x, y, h = path.pose(s0_m + stations_m)
    lat = np.asarray(laterals_m, np.float64)
    nx, ny = -np.sin(h), np.cos(h)
    return np.stack([x[:, None] + lat[None] * nx[:, None], y[:, None] + lat[None] * ny[:, None]], -1)


def seen_points(points_xy: np.ndarray, ranges_m: np.ndarray, elevation_rad: np.ndarray, mount_xyz, *,
                band_m: tuple[float, float], max_distance_m: float, fov_half_deg: float,
                tolerance_m: float) -> np.ndarray:
    """(N,) True where a car at ``points_xy`` (N, 2, ego frame) would have been in this scan.

    A lidar ray certifies the stretch of its path where it runs through the height band of cars
    (``band_m``: the perception's ``V_L .. V_H``) up to where it hit something: a car there would
    have stopped it. The sensor sits above the roofs, so a ray at -1 deg passes over a car 8 m
    ahead and covers 14-50 m behind it, while the lower rays stop at that car. A point counts as
    seen if the nearest ray in azimuth of some channel covers its horizontal distance from the
    sensor (within ``tolerance_m``: the cell of a hit is seen), and the perception keeps it
    (within ``max_distance_m`` of the ego's origin, outside the side wedges of
    ``fov_half_deg``).

    ranges_m: (C, A) the scan's ranges along each ray (inf: no hit), channels at
    ``elevation_rad`` (C,), azimuth a at ``2 pi a / A`` counter-clockwise from +x;
    mount_xyz: the sensor in the ego frame (its height above the road)."""
    ranges = np.asarray(ranges_m, np.float64)
    n_az = ranges.shape[1]
    el = np.asarray(elevation_rad, np.float64).reshape(-1, 1)
    mount = np.asarray(mount_xyz, np.float64).reshape(3)
    z_lo, z_hi = band_m
    slope = np.tan(el)  # height gained per metre of horizontal travel
    with np.errstate(divide="ignore", invalid="ignore"):
        d1, d2 = (z_lo - mount[2]) / slope, (z_hi - mount[2]) / slope
    flat_inside = (slope == 0) & (z_lo <= mount[2]) & (mount[2] <= z_hi)
    d_lo = np.where(slope == 0, np.where(flat_inside, 0.0, np.inf), np.maximum(np.minimum(d1, d2), 0.0))
    d_hi = np.where(slope == 0, np.where(flat_inside, np.inf, -np.inf), np.maximum(d1, d2))
    end = np.minimum(d_hi, ranges * np.cos(el))  # (C, A) horizontal reach inside the band

    p = np.asarray(points_xy, np.float64).reshape(-1, 2)
    rel = p - mount[:2]
    d = np.hypot(rel[:, 0], rel[:, 1])
    ray = np.rint(np.arctan2(rel[:, 1], rel[:, 0]) / (2 * math.pi / n_az)).astype(np.int64) % n_az
    covered = ((d[None] >= d_lo - tolerance_m) & (d[None] <= end[:, ray] + tolerance_m)).any(axis=0)
    az = np.abs(np.degrees(np.arctan2(p[:, 1], p[:, 0])))
    kept = (np.hypot(p[:, 0], p[:, 1]) < max_distance_m) & ((az <= fov_half_deg) | (az >= 180.0 - fov_half_deg))
    return covered & kept


def lane_view(path: ReferencePath, observed: np.ndarray, observed_times_s, predicted: np.ndarray,
              predicted_times_s, *, spec: GridSpec, limits: VehicleLimits, config: OvertakeConfig,
              seen: Callable[[np.ndarray], np.ndarray] | None, ego_s_m: float, ego_speed_mps: float,
              route_left_m: float, occupied_threshold: float, predicted_threshold: float,
              reach_speed_mps: float | None = None, reach_margin_m: float = 0.0) -> LaneView:
    """The ``LaneView`` of one tick.

    path: the route in the ego frame at t. observed: (P, H, W) the memory's grids, oldest first,
    in the ego frame at t, at ``observed_times_s`` (P,); predicted: (K, H, W) the predictor's
    grids (K = 0 allowed) at ``predicted_times_s`` (K,) after t, occupied above
    ``predicted_threshold`` (the observed ones above
    ``occupied_threshold``). seen: points (N, 2) -> (N,) whether the current scan would have
    shown a car there (``seen_points``); None: every point of the grid. ego_s_m,
    ego_speed_mps, route_left_m: see ``LaneView``.

    reach_speed_mps, reach_margin_m: the temporal planner's reachability gate (``reach``) on the
    predicted frames, with only the passing lane as its source besides the grid's border: a
    predicted cell counts only where a car that moved in the passing lane, or one entering the
    grid, could be by then. In the first predicted second a car gets into the passing lane along
    it; one that crosses into it (the leader pulling out, a car from the kerb) shows in the
    observed frames, which count everywhere. Left as sources, the leader's blur in the network's
    grids, which spreads past the centre line as soon as the ego turns out, and roadside objects
    newly in view would block the lane from 13-33 m ahead. None: no gate."""
    cfg = config
    obs = np.asarray(observed)
    pred = np.asarray(predicted).reshape((-1,) + spec.shape)
    t_pred = np.asarray(predicted_times_s, np.float64).reshape(-1)
    early = t_pred <= cfg.predicted_horizon_s + 1e-9
    pred, t_pred = pred[early], t_pred[early]
    t_obs = np.asarray(observed_times_s, np.float64).reshape(-1)
    origin = np.zeros(2)
    s0 = path.project(origin).s_m
    lateral0 = float(path.distance(origin[None], signed=True)[0])
    front, rear = limits.front_m, limits.rear_m
    reach = spec.x_max_m + 5.0
    stations = np.arange(-(cfg.clear_behind_m + limits.length_m + 10.0), reach, STATION_STEP_M)
    n_s = len(stations)
    own_pts = _raster(path, s0, stations, OWN_LANE_SAMPLES_M)
    pass_pts = _raster(path, s0, stations, cfg.lane_offset_m + np.asarray(PASSING_LANE_SAMPLES_M))
    pts = np.concatenate([own_pts, pass_pts], axis=1).reshape(-1, 2)
    rows, cols = spec.xy_to_cell(pts)
    inside = spec.inside(rows, cols)
    rows, cols = np.where(inside, rows, 0), np.where(inside, cols, 0)

    def occupied(grids: np.ndarray, threshold: float) -> np.ndarray:  # (F, S, Lown + Lpass)
        vals = grids[:, rows, cols] > threshold
        return (vals & inside).reshape(len(grids), n_s, -1)

    n_own = len(OWN_LANE_SAMPLES_M)
    occ_new = occupied(obs[-1:], occupied_threshold)[0]
    occ_old = occupied(obs[:1], occupied_threshold)[0]

    # The leader: its rear now, and where it was in the oldest frame (within the distance the
    # fastest car covers over the memory, behind it).
    own_new = occ_new[:, :n_own].any(axis=1)
    ahead = own_new & (stations > front)
    gap = speed = None
    # a car whose body reaches back to the ego's front is beside it, not a leader to measure
    if ahead.any() and stations[np.argmax(ahead)] > front + 2 * STATION_STEP_M:
        r_new = float(stations[np.argmax(ahead)])
        gap = r_new - front
        dt = float(t_obs[-1] - t_obs[0]) if len(t_obs) > 1 else 0.0
        if dt > 0:
            own_old = occ_old[:, :n_own].any(axis=1)
            near = own_old & (stations >= r_new - limits.max_speed_mps * dt - 1.0) & (stations <= r_new + 1.0)
            if near.any():
                speed = (r_new - float(stations[np.argmax(near)])) / dt

    occ_pred = occupied(pred, predicted_threshold) if len(pred) else np.zeros((0,) + occ_new.shape, bool)
    if reach_speed_mps is not None and len(pred) and len(obs) >= 2:
        # the passing lane's cells, sampled every half station step across, from half a cell
        # inside the centre line (a cell on it holds the leader's edge when the ego is askew)
        lo = cfg.lane_offset_m - 0.5 * LANE_WIDTH_M + 0.5 * spec.resolution_m
        hi = cfg.lane_offset_m + 0.5 * LANE_WIDTH_M
        lane = _raster(path, s0, stations, np.arange(lo, hi + 1e-9, 0.5 * STATION_STEP_M)).reshape(-1, 2)
        lr, lc = spec.xy_to_cell(lane)
        keep = spec.inside(lr, lc)
        in_lane = np.zeros(spec.shape, bool)
        in_lane[lr[keep], lc[keep]] = True
        reach = reachable(obs[0] <= occupied_threshold, obs[-1] <= occupied_threshold, t_pred,
                          reach_speed_mps, reach_margin_m, spec, not_sources=~in_lane)
        occ_pred &= (reach[:, rows, cols] & inside).reshape(len(pred), n_s, -1)
    occ_pred = occ_pred.any(axis=0) if len(pred) else np.zeros_like(occ_new)

    def car_wide(mask: np.ndarray) -> np.ndarray:  # (S, L) -> (S,): two adjacent lateral samples
        return (mask[:, 1:] & mask[:, :-1]).any(axis=1)

    blocked_pass = occ_new[:, n_own:].any(axis=1) | car_wide(occ_pred[:, n_own:])
    hid = ~inside.reshape(n_s, -1)[:, n_own:]
    if seen is not None:
        hid |= ~np.asarray(seen(pass_pts.reshape(-1, 2)), bool).reshape(n_s, -1)
    hidden_pass = car_wide(hid)
    cap = float(stations[-1])

    def first_from(mask: np.ndarray, r_from: float) -> float:
        m = mask & (stations >= r_from)
        return (float(stations[np.argmax(m)]) if m.any() else cap) - r_from

    free_ahead = first_from(blocked_pass | hidden_pass, front)
    blocked_ahead = first_from(blocked_pass, rear)
    behind = (stations >= -cfg.clear_behind_m) & (stations <= front)
    # the lane to return to, as observed now: the leader's predicted future lies ahead of it,
    # where the slower leader will not be when the ego gets there
    own_free = ~occ_new[:, :n_own].any(axis=1)
    return LaneView(ego_s_m=float(ego_s_m), ego_lateral_m=lateral0, ego_speed_mps=float(ego_speed_mps),
                    leader_gap_m=gap, leader_speed_mps=speed,
                    free_ahead_m=free_ahead, blocked_ahead_m=blocked_ahead,
                    clear_behind=not bool((blocked_pass & behind).any()), stations_m=stations,
                    own_lane_free=own_free, route_left_m=float(route_left_m))


def pass_duration_s(gap_m: float, leader_speed_mps: float, speed_mps: float, limits: VehicleLimits,
                    config: OvertakeConfig) -> float:
    """How long a pass takes at ``speed_mps`` past a leader ``gap_m`` ahead at
    ``leader_speed_mps``: the two lane changes plus the time to gain the gap, both cars' lengths
    and the return gap (inf when the ego is not faster)."""
    gain = speed_mps - leader_speed_mps
    if gain <= 0:
        return math.inf
    return 2 * config.lane_change_s + (gap_m + 2 * limits.length_m + config.return_gap_m) / gain


def may_start(view: LaneView, ref_speed_mps: float, limits: VehicleLimits, config: OvertakeConfig) -> bool:
    """Whether a pass may start now (the start rule of the module docstring)."""
    cfg = config
    if view.leader_gap_m is None or view.leader_speed_mps is None or view.leader_gap_m > cfg.trigger_gap_m:
        return False
    v_l = view.leader_speed_mps
    if v_l > cfg.slow_ratio * ref_speed_mps or ref_speed_mps - v_l < cfg.min_speed_gain_mps:
        return False
    if v_l < -ONCOMING_SPEED_MPS:
        return False  # coming toward the ego in its lane: a car to avoid, not one to pass
    if view.ego_speed_mps > v_l + cfg.settle_speed_mps or abs(view.ego_lateral_m) > cfg.in_lane_tolerance_m:
        return False  # still closing in, or off its lane: not following yet
    if not view.clear_behind or view.free_ahead_m < cfg.clear_ahead_m:
        return False
    v_pass = min(ref_speed_mps + cfg.pass_speed_gain_mps, limits.max_speed_mps)
    duration = pass_duration_s(view.leader_gap_m, v_l, v_pass, limits, cfg)
    if view.route_left_m < v_pass * duration:
        return False
    if cfg.unseen_speed_mps is not None and view.free_ahead_m < (v_pass + cfg.unseen_speed_mps) * duration:
        return False
    return True


def leader_passed(state: PassState, view: LaneView, t_s: float, limits: VehicleLimits,
                  config: OvertakeConfig) -> bool:
    """Whether the tracked leader's front is ``return_gap_m`` behind the ego's rear and the
    ego's lane is free from there to ``return_gap_m`` ahead of its front."""
    gap = config.return_gap_m
    leader_rear = state.leader_at(t_s)
    if leader_rear is None:
        return False
    rear, front = limits.rear_m, limits.front_m
    if view.ego_s_m + rear - (leader_rear + limits.length_m) < gap:
        return False
    r = view.stations_m
    span = (r >= rear - gap) & (r <= front + gap)
    return bool(view.own_lane_free[span].all())


def beside_rear_m(state: PassState, view: LaneView, t_s: float) -> float | None:
    """The tracked leader's rear along the route as the ego's lane shows it now, wherever the
    leader is (ahead, beside or behind the ego): the first station of the occupied run of
    ``view.own_lane_free`` that starts nearest where the leader is expected, if within
    ``LEADER_MATCH_M`` of it (None: no leader tracked, or none there)."""
    expected = state.leader_at(t_s)
    if expected is None:
        return None
    occupied = ~view.own_lane_free
    starts = occupied & ~np.concatenate([[False], occupied[:-1]])
    rears = view.stations_m[starts] + view.ego_s_m
    if not len(rears):
        return None
    best = float(rears[np.argmin(np.abs(rears - expected))])
    return best if abs(best - expected) <= LEADER_MATCH_M else None


def track_leader(state: PassState, view: LaneView, t_s: float, limits: VehicleLimits, *,
                 beside: bool = False) -> PassState:
    """``state`` with the leader seen in ``view``. While following or pulling out, the car ahead
    is the leader; later, a car ahead counts only where the tracked leader is expected (within
    ``LEADER_MATCH_M``). Beside or behind the ego, out of the 'ahead' sample, the leader is
    carried on at its speed; with ``beside``, corrected by where the ego's lane shows its rear
    (``beside_rear_m``; an alpha-beta filter with gains ``BESIDE_GAINS``): a leader that speeds
    up during the pass is otherwise tracked metres behind where it is."""
    seen = None
    if view.leader_gap_m is not None and view.leader_speed_mps is not None:
        seen = view.ego_s_m + limits.front_m + view.leader_gap_m
    expected = state.leader_at(t_s)
    same = seen is not None and expected is not None and abs(seen - expected) <= LEADER_MATCH_M
    if state.phase not in ("following", "pulling_out") and not same:
        measured = beside_rear_m(state, view, t_s) if beside else None
        if measured is None or expected is None:
            return state
        dt = max(t_s - state.leader_t_s, 1e-3)
        alpha, beta = BESIDE_GAINS
        error = measured - expected
        return replace(state, leader_s_m=expected + alpha * error, leader_t_s=t_s,
                       leader_speed_mps=(state.leader_speed_mps or 0.0) + beta * error / dt)
    if seen is None:
        return replace(state, leader_since_s=None) if state.phase == "following" else state
    since = state.leader_since_s if same and state.leader_since_s is not None else t_s
    speed = view.leader_speed_mps
    if same and state.leader_speed_mps is not None:  # cells of 0.8 m over the memory's 2 s: smooth
        speed = (1.0 - LEADER_SPEED_GAIN) * state.leader_speed_mps + LEADER_SPEED_GAIN * speed
    return replace(state, leader_s_m=seen, leader_speed_mps=speed, leader_t_s=t_s, leader_since_s=since)


def committed(state: PassState, view: LaneView, t_s: float, limits: VehicleLimits, config: OvertakeConfig) -> bool:
    """Whether cutting in ahead of the leader is sooner than falling back behind it, both at
    constant relative acceleration from the present relative speed w: ahead, the ego's rear
    ``urgent_return_gap_m`` past the leader's front, accelerating at ``limits.max_accel_mps2``;
    behind, its front 1 m short of the leader's rear, braking at ``abort_decel_mps2``. Never
    while the ego's front is short of the leader's rear: there, falling back is only not closing
    in, and a cut-in would have to gain the leader's whole length beside it."""
    past = past_leader_m(state, view, t_s, limits)
    if past <= 0:  # no leader tracked (-inf), or the ego's front short of its rear
        return False
    w = view.ego_speed_mps - (state.leader_speed_mps or 0.0)
    a, b = limits.max_accel_mps2, config.abort_decel_mps2
    to_ahead = 2 * limits.length_m + config.urgent_return_gap_m - past  # the ego's rear to the gap past the leader's front
    to_behind = past + 1.0  # how far it must drop back
    t_ahead = 0.0 if to_ahead <= 0 else (-w + math.sqrt(w * w + 2 * a * to_ahead)) / a
    # w t - b t^2 / 2 = -to_behind: the later root; none (the ego never gets that far) -> 0
    disc = w * w + 2 * b * to_behind
    t_behind = 0.0 if disc < 0 or (to_behind <= 0 and w <= 0) else (w + math.sqrt(disc)) / b
    return t_ahead < t_behind


def decide(state: PassState, view: LaneView, t_s: float, ref_speed_mps: float, limits: VehicleLimits,
           config: OvertakeConfig) -> PassState:
    """The next ``PassState`` (module docstring)."""
    cfg = config
    state = track_leader(state, view, t_s, limits, beside=cfg.track_beside)
    phase = state.phase

    def to(new: str, **kw) -> PassState:
        return replace(state, phase=new, since_s=t_s, **kw)

    if phase == "following":
        followed = state.leader_since_s is not None and t_s - state.leader_since_s >= cfg.min_follow_s
        if followed and t_s >= state.retry_at_s and may_start(view, ref_speed_mps, limits, cfg):
            return to("pulling_out", started_s=t_s, conflict_since_s=None)
        return state
    if phase in ("pulling_out", "passing"):
        if leader_passed(state, view, t_s, limits, cfg):
            return to("returning")
        if view.blocked_ahead_m >= cfg.clear_ahead_m:
            state = replace(state, conflict_since_s=None)
        elif state.conflict_since_s is None:
            state = replace(state, conflict_since_s=t_s)
        since = state.conflict_since_s
        conflict = since is not None and t_s - since >= cfg.conflict_confirm_s - 1e-9
        if conflict and committed(state, view, t_s, limits, cfg):
            # ahead is sooner than behind: the route at the reference speed, so that the planner
            # cuts in as soon as the leader is clear (the passing lane would hold it there)
            return to("returning")
        if conflict or t_s - state.started_s > cfg.max_pass_s:
            return to("aborted", retry_at_s=t_s + cfg.retry_after_s, aborted=state.aborted + 1)
        if phase == "pulling_out" and view.ego_lateral_m >= cfg.lane_offset_m - 2 * cfg.in_lane_tolerance_m:
            return to("passing")
        return state
    if abs(view.ego_lateral_m) <= cfg.in_lane_tolerance_m:  # returning or aborted, back in the lane
        return to("following", completed=state.completed + (phase == "returning"))
    return state


def past_leader_m(state: PassState, view: LaneView, t_s: float, limits: VehicleLimits) -> float:
    """How far the ego's front is past the tracked leader's rear along the route (m; negative:
    behind it; -inf: no leader tracked)."""
    leader_rear = state.leader_at(t_s)
    if leader_rear is None:
        return -math.inf
    return view.ego_s_m + limits.front_m - leader_rear


def target_speed_mps(state: PassState, view: LaneView, t_s: float, ref_speed_mps: float, limits: VehicleLimits,
                     config: OvertakeConfig) -> float:
    """The speed the planner aims for in this phase (m/s), with the ego's front where ``view``
    shows it at ``t_s`` against the tracked leader's rear (``past_leader_m``):

    - aborted: the leader's speed, ``fall_back_speed_mps`` less while the ego's front is past the
      leader's rear, so as to drop back and fall in behind it;
    - pulling out and passing: ``pass_speed_gain_mps`` above the reference, so that the ego spends
      less time in the passing lane;
    - returning while still beside the leader (a committed cut-in: its front less than two car
      lengths and the return gap past the leader's rear): the same pass speed, so as to clear it;
    - the reference speed otherwise (the planner caps it at the vehicle's limit)."""
    past = past_leader_m(state, view, t_s, limits)
    if state.phase == "aborted" and state.leader_speed_mps is not None:
        drop = config.fall_back_speed_mps if past > 0 else 0.0
        return min(ref_speed_mps, max(state.leader_speed_mps - drop, 0.0))
    beside = -math.inf < past < 2 * limits.length_m + config.return_gap_m
    if state.phase in ("pulling_out", "passing") or (state.phase == "returning" and beside):
        return ref_speed_mps + config.pass_speed_gain_mps
    return ref_speed_mps


__all__ = ["BESIDE_GAINS", "LaneView", "OvertakeConfig", "PHASES", "PassState", "beside_rear_m", "committed",
           "decide", "lane_view", "leader_passed", "left_kerb_m", "may_start", "pass_duration_s", "past_leader_m",
           "path_offset_m", "seen_points", "target_speed_mps", "track_leader"]
