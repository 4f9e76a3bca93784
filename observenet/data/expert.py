"""The privileged expert driver: the paper's "manual driving" that records the dataset.

The expert reads the scenario (its route, the road layout with the static boxes, and every
other vehicle's scripted future, ``TrafficAgent.planned_xy`` shifted along its path so that it
starts at the vehicle's measured position, with the measured lateral and heading errors
decaying) and, every control tick (10 Hz), searches a lattice of manoeuvres over a
``HORIZON_S`` (5 s) horizon:

- lateral: a quintic in the route's arc length from the current lateral state (offset, slope,
  curvature) to a target offset from the reference route, over one of a few ramp lengths, then
  held (plus the previous plan continued, so a chosen manoeuvre is not re-stretched every tick);
- longitudinal: ramps from the current speed to a target speed (0 .. ~1.15 x the desired speed,
  and the nearby vehicles' speeds) at the style's comfortable rate, plus hard braking.

Every (lateral, longitudinal) pair is rolled out with a kinematic model and checked, vectorised,
against the other vehicles' predicted footprints at the same times (separating-axis test of
oriented rectangles, with a style-dependent margin) and against a precomputed grid of where the
body centre may be (on the paved road, clear of the static boxes). The cost adds speed
deviation, lateral deviation from the reference, hysteresis on the target offset and speed,
lateral and longitudinal comfort, and a soft penalty on coming closer to another vehicle than
the style's preferred gap (with a time headway along the ego's axis). The chosen path (the
reference route shifted along its normal) is tracked with ``LqrPathFollower``'s steering and the
plan's speed one tick ahead.

An ``ExpertStyle`` per episode (``ExpertStyle.sample``) changes the desired speed, gaps, margins,
comfort limits, lane-change time, in-lane bias, side preference and command noise, so that
"all vehicles were driven in a different manner each time".

How one tick reads (``ExpertDriver.act``), top to bottom:

1. ``_start_state``: where the plan starts (route coordinates, the previous plan's speed and
   lateral state unless the car has left them);
2. ``_lateral_candidates`` and ``_longitudinal``: the lattice (K lateral x N longitudinal);
3. ``_rollout``: every pair's body poses over the horizon, (K, N, T);
4. ``_cost_terms``: one small function per term (``_static_cost``, ``_clearance_cost``,
   ``_proximity_cost``, ``_speed_cost``, ``_accel_cost``, ``_speed_hysteresis_cost``,
   ``_lateral_offset_cost``, ``_lateral_comfort_cost``, ``_target_hysteresis_cost``,
   ``_side_cost``), summed by ``_CostTerms.total``;
5. ``_select`` and ``_commit``: the cheapest pair becomes the plan;
6. ``_track`` and ``_noise_and_limits``: the command that follows it.

The terms' weights and thresholds live in ``ExpertWeights`` (``ExpertStyle.weights``); the
lattice's geometry is the module constants below.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sim_pybullet.route import Route, wrap_angle
from sim_pybullet.state import Command
from sim_pybullet.traffic import LqrPathFollower
from sim_pybullet.vehicle import VehicleParams

if TYPE_CHECKING:
    from sim_pybullet.runner import Observation
    from sim_pybullet.scenarios.base import Scenario
    from sim_pybullet.state import EgoState
    from sim_pybullet.traffic import TrafficAgent

# Planner constants (not style-dependent).
HORIZON_S = 5.0  # planning horizon
PLAN_DT_S = 0.2  # time step of the rollouts
HARD_DECEL_MPS2 = 5.5  # emergency braking (the vehicle limit is 6 m/s^2)
LATERAL_TARGETS_M = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.75, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
SPEED_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.75, 0.9, 1.0, 1.15)
ROAD_MARGIN_M = 0.25  # body to paved edge
STATIC_MARGIN_M = 0.4  # body to static boxes
GRID_DS_M = 0.5  # free grid: arc-length step
GRID_DD_M = 0.1  # free grid: lateral step
GRID_DMAX_M = 8.0  # free grid: lateral extent either side of the route
MAX_LAT_ACCEL_MPS2 = 5.0  # lateral manoeuvres above this are not considered
REPLAN_RESET_M = 0.6  # re-initialise the lateral plan from the measurement beyond this error


@dataclass(frozen=True)
class ExpertWeights:
    """The planner's weights and thresholds (the same for every style unless set).

    Costs are dimensionless; a weight's name says what it multiplies. The hard terms are
    orders of magnitude apart, so that touching a vehicle (1e6) loses to leaving the road
    (1e5), which loses to cutting the hard margin (1e4), which loses to a manoeuvre above
    the lateral-acceleration limit (1e3), which outweighs the soft terms.
    """

    # -- start state and candidates -------------------------------------------------------
    plan_speed_reset_mps: float = 1.0  # restart the speed plan from the measurement beyond this error
    ramp_min_speed_mps: float = 3.0  # ramp lengths are computed from at least this speed
    quick_ramp_time_s: float = 1.8  # duration of the quick lateral manoeuvre
    quick_ramp_min_m: float = 10.0  # shortest quick manoeuvre
    usual_ramp_min_m: float = 14.0  # shortest manoeuvre at the style's lane-change time
    slow_ramp_factor: float = 1.5  # the slow manoeuvre takes this many lane-change times
    slow_ramp_min_m: float = 22.0  # shortest slow manoeuvre
    continued_ramp_min_m: float = 6.0  # the previous plan continued ends at least this far ahead
    target_check_time_s: float = 2.0  # targets must be on the road this far ahead (in time) ...
    target_check_extra_m: float = 10.0  # ... plus this distance
    target_edge_margin_m: float = 0.5  # targets stay this far inside the free grid's lateral extent
    top_speed_margin_mps: float = 0.5  # the fastest plan considered exceeds the top target by this
    follow_min_cos: float = 0.7  # a vehicle's speed is a target if cos(heading difference) exceeds this
    follow_min_speed_mps: float = 0.3  # ... and it moves faster than this
    hard_brake_min_drop_mps: float = 0.5  # hard braking only to targets this much below the speed
    # -- predictions ----------------------------------------------------------------------
    agent_error_decay_s: float = 1.5  # time constant of a vehicle's tracking-error decay
    agent_reach_extra_m: float = 10.0  # vehicles beyond the horizon's reach plus this are ignored
    agent_near_extra_m: float = 12.0  # ... and those never within the ego's reach plus this
    # -- hard terms -----------------------------------------------------------------------
    static_cost: float = 1e5  # body centre off the road or on a static box
    contact_gap_m: float = 0.05  # a gap below this counts as contact
    contact_cost: float = 1e6  # contact with a vehicle
    margin_cost: float = 1e4  # inside the style's hard margin to a vehicle
    margin_growth_mps: float = 0.04  # the hard margin grows with the prediction time
    margin_per_rel_speed_s: float = 0.015  # ... and with the relative speed
    # -- soft terms -----------------------------------------------------------------------
    preferred_gap_per_rel_speed_spm: float = 0.05  # relative growth of the lateral preferred gap per m/s
    proximity_violation_max: float = 1.5  # the relative intrusion into the preferred zone is capped here
    proximity_weight_per_s: float = 3.0  # squared intrusion, summed over vehicles, per second
    speed_norm_min_mps: float = 1.0  # speed errors are relative to max(desired speed, this)
    speed_weight: float = 12.0  # mean squared relative speed error over the horizon
    accel_weight: float = 0.5  # squared acceleration (relative to the style's) times its duration share
    hard_brake_cost: float = 3.0  # any hard braking
    speed_hysteresis_weight: float = 0.5  # squared relative change of the target speed
    offset_weight_per_m2: float = 0.04  # mean squared lateral offset from the biased reference
    target_weight_per_m2: float = 0.01  # squared target offset from the biased reference
    comfort_samples: int = 9  # points along a ramp where its curvature is checked
    comfort_min_speed_mps: float = 2.0  # lateral acceleration is computed from at least this speed
    comfort_weight: float = 0.2  # squared peak lateral acceleration (relative to the style's)
    over_limit_cost: float = 1e3  # peak lateral acceleration above MAX_LAT_ACCEL_MPS2
    retarget_weight_per_m: float = 0.1  # change of the target offset from the previous plan's
    retarget_cap_m: float = 1.0  # ... counted up to this
    new_manoeuvre_cost: float = 0.03  # any new manoeuvre (the previous plan continued is free)
    side_weight: float = 0.1  # passing on the side the style does not prefer
    # -- tracking -------------------------------------------------------------------------
    path_behind_m: float = 4.0  # the tracked path starts this far behind the ego
    path_ahead_min_m: float = 25.0  # ... and reaches at least this far ahead
    path_ahead_extra_m: float = 10.0  # ... or the horizon's distance plus this
    path_step_m: float = 1.0  # spacing of the tracked path's points
    speed_noise_min_mps: float = 0.5  # no speed noise at or below this command


@dataclass(frozen=True)
class ExpertStyle:
    """How one episode's expert drives.

    aggressiveness: 0 (cautious: low accelerations, large margins, slow lane changes) .. 1;
    preferred_gap_m: body-to-body clearance it tries to keep from other vehicles;
    speed_factor: multiplies the scenario's reference speed;
    command_noise: 0..1, scales small Gaussian noise on the commands (up to 0.006 rad of
    steering and 0.15 m/s of speed);
    lateral_preference: -1 (prefers passing right) .. +1 (prefers passing left), used when
    both work;
    headway_s: time gap it keeps to a vehicle ahead (added to the preferred gap);
    lane_change_time_s: its usual lateral manoeuvre duration;
    lane_bias_m: where in the lane it likes to drive, positive left of the reference;
    weights: the planner's cost weights and thresholds (``ExpertWeights``; not sampled).
    """

    aggressiveness: float = 0.5
    preferred_gap_m: float = 1.3
    speed_factor: float = 1.0
    command_noise: float = 0.0
    lateral_preference: float = 0.0
    headway_s: float = 1.2
    lane_change_time_s: float = 3.0
    lane_bias_m: float = 0.0
    weights: ExpertWeights = field(default_factory=ExpertWeights)

    def __post_init__(self) -> None:
        checks = {"aggressiveness": (0.0, 1.0), "preferred_gap_m": (0.3, 3.0), "speed_factor": (0.5, 1.5),
                  "command_noise": (0.0, 1.0), "lateral_preference": (-1.0, 1.0), "headway_s": (0.3, 3.0),
                  "lane_change_time_s": (1.5, 6.0), "lane_bias_m": (-0.5, 0.5)}
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if not (lo <= value <= hi):
                raise ValueError(f"ExpertStyle.{name}={value} outside [{lo}, {hi}]")

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "ExpertStyle":
        """One style per episode, drawn from ``rng``."""
        aggr = float(rng.uniform(0.0, 1.0))
        return cls(aggressiveness=aggr,
                   preferred_gap_m=float(rng.uniform(1.0, 1.8) - 0.3 * aggr),
                   speed_factor=float(rng.uniform(0.88, 1.08)),
                   command_noise=float(rng.uniform(0.0, 1.0)),
                   lateral_preference=float(rng.uniform(-1.0, 1.0)),
                   headway_s=float(rng.uniform(0.9, 1.6) - 0.3 * aggr),
                   lane_change_time_s=float(rng.uniform(2.6, 3.8) - 0.6 * aggr),
                   lane_bias_m=float(rng.uniform(-0.15, 0.15)))

    # -- derived limits -------------------------------------------------------------------
    @property
    def accel_mps2(self) -> float:
        return 1.2 + 1.3 * self.aggressiveness

    @property
    def decel_mps2(self) -> float:
        return 2.0 + 1.5 * self.aggressiveness

    @property
    def lat_accel_mps2(self) -> float:
        """Comfortable lateral acceleration."""
        return 1.2 + 1.3 * self.aggressiveness

    @property
    def margin_m(self) -> float:
        """Hard clearance to other vehicles in the plan (grows with the prediction time)."""
        return 0.6 - 0.25 * self.aggressiveness

    @property
    def steer_noise_rad(self) -> float:
        return 0.006 * self.command_noise

    @property
    def speed_noise_mps(self) -> float:
        return 0.15 * self.command_noise


def _free_grid(scenario: "Scenario", frame: Route, params: VehicleParams) -> np.ndarray:
    """Boolean grid (S, D) over (route arc length, lateral offset) of the body centre: True
    where a body aligned with the route lies on a paved road (``ROAD_MARGIN_M`` inside its
    edges) and ``STATIC_MARGIN_M`` clear of every static box."""
    s_grid = np.arange(0.0, frame.length_m + 40.0, GRID_DS_M)
    d_grid = np.arange(-GRID_DMAX_M, GRID_DMAX_M + 1e-9, GRID_DD_M)
    x0, y0, h = frame.pose(s_grid)
    X = x0[:, None] - d_grid[None] * np.sin(h)[:, None]
    Y = y0[:, None] + d_grid[None] * np.cos(h)[:, None]
    hl, hw = params.length_m / 2, params.width_m / 2
    layout = scenario.world.layout
    free = np.zeros(X.shape, bool)
    for road in layout.roads:
        c, s = np.cos(road.heading_rad), np.sin(road.heading_rad)
        rx, ry = X - road.start_xy[0], Y - road.start_xy[1]
        along, across = rx * c + ry * s, -rx * s + ry * c
        dpsi = h - road.heading_rad
        ext_al = (hl * np.abs(np.cos(dpsi)) + hw * np.abs(np.sin(dpsi)))[:, None]
        ext_ac = (hl * np.abs(np.sin(dpsi)) + hw * np.abs(np.cos(dpsi)))[:, None]
        free |= (along >= ext_al) & (along <= road.length_m - ext_al) & \
            (np.abs(across) <= road.half_width_m - ext_ac - ROAD_MARGIN_M)
    reach = GRID_DMAX_M + hl + hw + STATIC_MARGIN_M
    for box in layout.boxes:
        half_diag = 0.5 * np.hypot(box.length_m, box.width_m)
        # Rows near the box only.
        d2 = (x0 - box.x_m) ** 2 + (y0 - box.y_m) ** 2
        rows = np.flatnonzero(d2 < (reach + half_diag) ** 2)
        if rows.size == 0:
            continue
        c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
        rx, ry = X[rows] - box.x_m, Y[rows] - box.y_m
        u, v = rx * c + ry * s, -rx * s + ry * c
        dpsi = h[rows] - box.yaw_rad
        ext_u = (hl * np.abs(np.cos(dpsi)) + hw * np.abs(np.sin(dpsi)))[:, None]
        ext_v = (hl * np.abs(np.sin(dpsi)) + hw * np.abs(np.cos(dpsi)))[:, None]
        hit = (np.abs(u) < box.length_m / 2 + ext_u + STATIC_MARGIN_M) & \
            (np.abs(v) < box.width_m / 2 + ext_v + STATIC_MARGIN_M)
        free[rows] &= ~hit
    return free


def _quintic(d0: float, p0: float, q0: float, d_t: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Coefficients (K, 6) of d(sigma) from (d0, d0', d0'') at 0 to (d_t, 0, 0) at ``length``."""
    L = np.asarray(length, float)
    c0, c1, c2 = d0, p0, 0.5 * q0
    D = d_t - (c0 + c1 * L + c2 * L ** 2)
    P = -(c1 + 2 * c2 * L)
    Q = -2 * c2
    c3 = (10 * D - 4 * P * L + 0.5 * Q * L ** 2) / L ** 3
    c4 = (-15 * D + 7 * P * L - Q * L ** 2) / L ** 4
    c5 = (6 * D - 3 * P * L + 0.5 * Q * L ** 2) / L ** 5
    n = len(L)
    return np.stack([np.full(n, c0), np.full(n, c1), np.full(n, c2), c3, c4, c5], 1)


def _poly(coef: np.ndarray, sigma: np.ndarray, deriv: int = 0) -> np.ndarray:
    """Evaluate polynomials with coefficients ``coef`` (..., 6) (broadcast against ``sigma``)."""
    out = np.zeros(np.broadcast_shapes(coef.shape[:-1], sigma.shape))
    for k in range(5, deriv - 1, -1):
        factor = 1.0
        for j in range(deriv):
            factor *= k - j
        out = out * sigma + factor * coef[..., k]
    return out


@dataclass
class _LateralPlan:
    s_start_m: float
    length_m: float
    coef: np.ndarray  # (6,)
    target_m: float

    def state(self, s_m: float) -> tuple[float, float, float]:
        sig = np.clip(np.array(s_m - self.s_start_m), 0.0, self.length_m)
        return tuple(float(_poly(self.coef, sig, k)) for k in range(3))

    def offsets(self, s_m: np.ndarray) -> np.ndarray:
        sig = s_m - self.s_start_m
        d = _poly(self.coef, np.clip(sig, 0.0, self.length_m))
        p0 = float(self.coef[1])
        return np.where(sig < 0.0, self.coef[0] + p0 * sig, d)


@dataclass
class _Agent:
    traffic: "TrafficAgent"
    vehicle: object
    route: Route
    profile: object
    half_length_m: float
    half_width_m: float
    centre_offset_m: float


# -- one tick's intermediate values ---------------------------------------------------------
@dataclass
class _StartState:
    """Where this tick's plan starts: the ego's pose, route coordinates and plan state."""

    ego_xy: np.ndarray  # (2,) measured position
    phi_rad: float  # measured heading
    s_m: float  # arc length along the route
    v_mps: float  # start speed
    d_m: float  # lateral offset from the route
    slope: float  # d', the offset's derivative along the route
    d2_1pm: float  # d'', its second derivative


@dataclass
class _Prediction:
    """The nearby vehicles' predicted footprints over the horizon (T steps, M vehicles)."""

    x_m: np.ndarray  # (T, M) body centres
    y_m: np.ndarray  # (T, M)
    heading_rad: np.ndarray  # (T, M)
    half_length_m: np.ndarray  # (M,)
    half_width_m: np.ndarray  # (M,)
    speed_mps: np.ndarray  # (M,) measured now
    heading_now_rad: np.ndarray  # (M,) measured now


@dataclass
class _LateralCandidates:
    """K lateral manoeuvres: quintic ramps to a target offset, then held."""

    target_m: np.ndarray  # (K,) target offsets
    length_m: np.ndarray  # (K,) ramp lengths along the route
    coef: np.ndarray  # (K, 6) quintic coefficients in the ramp's arc length
    continued: bool  # candidate 0 is the previous plan continued
    previous_target_m: float | None  # the previous plan's target offset (None without one)


@dataclass
class _LongitudinalCandidates:
    """N speed profiles: ramps to a target speed at a constant acceleration, then held."""

    v_mps: np.ndarray  # (N, T) speed at the rollout times
    s_m: np.ndarray  # (N, T) distance travelled
    target_mps: np.ndarray  # (N,) target speeds
    accel_mps2: np.ndarray  # (N,) signed accelerations (0: hold)
    hard: np.ndarray  # (N,) hard braking


@dataclass
class _Rollout:
    """Every (lateral, longitudinal) pair's body over the horizon."""

    d_m: np.ndarray  # (K, N, T) lateral offset of the rear axle from the route
    s_abs_m: np.ndarray  # (N, T) arc length along the route
    sin_route: np.ndarray  # (N, T) sine of the route's heading there
    cos_route: np.ndarray  # (N, T)
    cos_body: np.ndarray  # (K, N, T) cosine of the body's heading
    sin_body: np.ndarray  # (K, N, T)
    cx_m: np.ndarray  # (K, N, T) body centre
    cy_m: np.ndarray  # (K, N, T)


@dataclass
class _CostTerms:
    """The lattice's cost terms; ``total`` is their sum, (K, N)."""

    big: np.ndarray  # (K, N) hard terms: static, contact, margin
    soft: np.ndarray  # (K, N) proximity to vehicles
    lat: np.ndarray  # (K, N) lateral offset
    speed: np.ndarray  # (N,) speed error
    acc: np.ndarray  # (N,) acceleration and speed hysteresis
    comf: np.ndarray  # (K,) lateral comfort
    hyst: np.ndarray  # (K,) target hysteresis
    side: np.ndarray  # (K,) side preference

    def total(self) -> np.ndarray:
        return (self.big + self.soft + self.lat + self.speed[None] + self.acc[None]
                + (self.comf + self.hyst + self.side)[:, None])


# -- candidates -----------------------------------------------------------------------------
def _ramp_lengths_m(v0_mps: float, style: ExpertStyle) -> np.ndarray:
    """The three lateral ramp lengths (3,): quick, the style's usual lane change, and slow.

    Each is a duration at the current speed with a minimum length, so that a slow car still
    changes its offset gently."""
    w = style.weights
    v_ramp = max(v0_mps, w.ramp_min_speed_mps)
    return np.array([max(v_ramp * w.quick_ramp_time_s, w.quick_ramp_min_m),
                     max(v_ramp * style.lane_change_time_s, w.usual_ramp_min_m),
                     max(v_ramp * style.lane_change_time_s * w.slow_ramp_factor, w.slow_ramp_min_m)])


def _follow_speeds(pred: _Prediction | None, phi_rad: float, v_top_mps: float, w: ExpertWeights) -> list[float]:
    """Current speeds of the predicted vehicles heading roughly the ego's way (and moving,
    below the top speed): target speeds that let the ego follow one of them."""
    if pred is None:
        return []
    return [float(v_a) for v_a, h_a in zip(pred.speed_mps, pred.heading_now_rad)
            if np.cos(wrap_angle(h_a - phi_rad)) > w.follow_min_cos and w.follow_min_speed_mps < v_a < v_top_mps]


def _speed_targets(v0_mps: float, v_des_mps: float, vmax_mps: float, follow_speeds: list[float],
                   style: ExpertStyle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target speeds (N,), their signed accelerations (N,) and hard-braking flags (N,).

    Comfortable ramps (the style's rates) go to fractions of the desired speed, to the
    followed vehicles' speeds and to the current speed (hold); hard braking
    (``HARD_DECEL_MPS2``) goes to a stop and to the followed speeds well below the current
    one. Duplicate (target, acceleration) pairs are dropped, keeping the first."""
    targets = [min(f * v_des_mps, vmax_mps) for f in SPEED_FRACTIONS] + \
        [float(np.clip(v, 0.0, vmax_mps)) for v in follow_speeds] + [v0_mps]
    vt, acc, hard = [], [], []
    for v in targets:
        if abs(v - v0_mps) < 1e-6:
            vt.append(v0_mps), acc.append(0.0), hard.append(False)
        else:
            vt.append(v), acc.append(style.accel_mps2 if v > v0_mps else -style.decel_mps2), hard.append(False)
    for v in [0.0] + [float(np.clip(v, 0.0, vmax_mps)) for v in follow_speeds]:
        if v < v0_mps - style.weights.hard_brake_min_drop_mps:
            vt.append(v), acc.append(-HARD_DECEL_MPS2), hard.append(True)
    vt, acc, hard = np.array(vt), np.array(acc), np.array(hard)
    key = np.round(vt, 2) * 100 + acc
    _, idx = np.unique(key, return_index=True)
    idx.sort()
    return vt[idx], acc[idx], hard[idx]


def _speed_profiles(v0_mps: float, vt: np.ndarray, acc: np.ndarray,
                    taus_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed and distance (N, T) at the rollout times of ramps from ``v0_mps`` to ``vt`` at
    ``acc``, held once reached."""
    t = taus_s[None]
    a = acc[:, None]
    t_r = np.where(a != 0, np.abs(vt[:, None] - v0_mps) / np.where(a != 0, np.abs(a), 1.0), 0.0)
    tt = np.minimum(t, t_r)
    v = v0_mps + a * tt
    s = v0_mps * tt + 0.5 * a * tt ** 2 + vt[:, None] * (t - tt)
    return v, s


# -- cost terms -----------------------------------------------------------------------------
def _horizon_weights(taus_s: np.ndarray) -> np.ndarray:
    """(T,) weights from 1 at the first rollout step down to ~0 at the horizon's end."""
    return (HORIZON_S - taus_s + PLAN_DT_S) / HORIZON_S


def _first_violation_weight(bad: np.ndarray, horizon_w: np.ndarray) -> np.ndarray:
    """For flags (..., T): 1 + the horizon weight of the first flagged step, 0 where none is
    flagged, so that an earlier violation weighs more (up to 2) than a later one."""
    any_bad = bad.any(-1)
    first = np.argmax(bad, -1)
    return np.where(any_bad, 1.0 + horizon_w[first], 0.0)


def _body_gaps(roll: _Rollout, pred: _Prediction,
               params: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Separations (K, N, T, M) of the ego's body from every predicted vehicle's.

    Returns the separation along the ego's axis, across it, and the gap (the separating-axis
    test's largest separation over both bodies' axes: negative where they overlap)."""
    ax, ay, ah, a_hl, a_hw = pred.x_m, pred.y_m, pred.heading_rad, pred.half_length_m, pred.half_width_m
    dx = ax - roll.cx_m[..., None]  # (K, N, T, M)
    dy = ay - roll.cy_m[..., None]
    ce, se = roll.cos_body[..., None], roll.sin_body[..., None]
    ca, sa = np.cos(ah), np.sin(ah)
    cD = np.abs(ce * ca + se * sa)
    sD = np.abs(se * ca - ce * sa)
    hl, hw = params.length_m / 2, params.width_m / 2
    sep_ue = np.abs(dx * ce + dy * se) - hl - (a_hl * cD + a_hw * sD)
    sep_ve = np.abs(dy * ce - dx * se) - hw - (a_hl * sD + a_hw * cD)
    sep_ua = np.abs(dx * ca + dy * sa) - a_hl - (hl * cD + hw * sD)
    sep_va = np.abs(dy * ca - dx * sa) - a_hw - (hl * sD + hw * cD)
    gap = np.maximum(np.maximum(sep_ue, sep_ve), np.maximum(sep_ua, sep_va))
    return sep_ue, sep_ve, gap


def _relative_speeds(pred: _Prediction, v0_mps: float, phi_rad: float) -> np.ndarray:
    """(M,) speed of each vehicle relative to the ego now: faster encounters get wider margins."""
    v_a, h_a = pred.speed_mps, pred.heading_now_rad
    return np.hypot(v_a * np.cos(h_a) - v0_mps * np.cos(phi_rad), v_a * np.sin(h_a) - v0_mps * np.sin(phi_rad))


def _static_cost(static_bad: np.ndarray, horizon_w: np.ndarray, w: ExpertWeights) -> np.ndarray:
    """(K, N): the body centre leaves the free grid (off the road, or on a static box)."""
    return w.static_cost * _first_violation_weight(static_bad, horizon_w)


def _clearance_cost(gap: np.ndarray, v_rel: np.ndarray, taus_s: np.ndarray, horizon_w: np.ndarray,
                    style: ExpertStyle) -> np.ndarray:
    """(K, N): contact with a vehicle, and coming inside the style's hard margin (which grows
    with the prediction time, as predictions get less certain, and with the relative speed)."""
    w = style.weights
    margin = (style.margin_m + w.margin_growth_mps * taus_s)[:, None] + w.margin_per_rel_speed_s * v_rel  # (T, M)
    return w.contact_cost * _first_violation_weight((gap < w.contact_gap_m).any(-1), horizon_w) + \
        w.margin_cost * _first_violation_weight((gap < margin).any(-1), horizon_w)


def _proximity_cost(sep_ue: np.ndarray, sep_ve: np.ndarray, v_rel: np.ndarray, v_lon: np.ndarray,
                    style: ExpertStyle) -> np.ndarray:
    """(K, N): time spent inside a vehicle's preferred zone, by how deep.

    The zone is the style's preferred gap across the ego's axis (wider for faster
    encounters) and the preferred gap plus a time headway along it; a rollout is inside
    where it is inside both."""
    w = style.weights
    pref_lat = style.preferred_gap_m * (1.0 + w.preferred_gap_per_rel_speed_spm * v_rel)
    pref_long = style.preferred_gap_m + style.headway_s * v_lon[None, :, :, None]
    viol = np.minimum((pref_long - sep_ue) / pref_long, (pref_lat - sep_ve) / pref_lat)
    viol = np.clip(viol, 0.0, w.proximity_violation_max)
    return w.proximity_weight_per_s * (viol ** 2).sum((-1, -2)) * PLAN_DT_S


def _speed_cost(v_lon: np.ndarray, v_des_mps: float, v_norm_mps: float, w: ExpertWeights) -> np.ndarray:
    """(N,): mean squared deviation from the desired speed, relative to it."""
    return w.speed_weight * np.mean(((v_lon - v_des_mps) / v_norm_mps) ** 2, -1)


def _accel_cost(lon: _LongitudinalCandidates, v0_mps: float, style: ExpertStyle) -> np.ndarray:
    """(N,): longitudinal comfort: the squared acceleration relative to the style's, times
    the share of the horizon it lasts, and a fixed cost for hard braking."""
    w = style.weights
    vt, acc = lon.target_mps, lon.accel_mps2
    t_change = np.where(acc != 0, np.abs(vt - v0_mps) / np.maximum(np.abs(acc), 1e-9), 0.0)
    return w.accel_weight * (acc / style.accel_mps2) ** 2 * np.minimum(t_change, HORIZON_S) / HORIZON_S \
        + np.where(lon.hard, w.hard_brake_cost, 0.0)


def _speed_hysteresis_cost(vt: np.ndarray, previous_target_mps: float, v_norm_mps: float,
                           w: ExpertWeights) -> np.ndarray:
    """(N,): squared change of the target speed from the previous plan's, so that the plan
    does not flip between speeds of similar cost."""
    return w.speed_hysteresis_weight * ((vt - previous_target_mps) / v_norm_mps) ** 2


def _lateral_offset_cost(d: np.ndarray, target_m: np.ndarray, bias_m: float, w: ExpertWeights) -> np.ndarray:
    """(K, N): distance from where the style likes to drive (the reference plus its bias):
    the mean squared offset along the rollout and the squared target offset."""
    return w.offset_weight_per_m2 * np.mean((d - bias_m) ** 2, -1) \
        + w.target_weight_per_m2 * (target_m[:, None] - bias_m) ** 2


def _lateral_comfort_cost(lat: _LateralCandidates, v0_mps: float, style: ExpertStyle) -> np.ndarray:
    """(K,): the squared peak lateral acceleration of the ramp at the current speed (from the
    peak of d'' along it), relative to the style's, and a large cost above
    ``MAX_LAT_ACCEL_MPS2``."""
    w = style.weights
    sig_s = np.linspace(0.0, 1.0, w.comfort_samples)[None] * lat.length_m[:, None]
    ddp = np.abs(_poly(lat.coef[:, None, :], sig_s, 2)).max(-1)  # (K,)
    a_lat = max(v0_mps, w.comfort_min_speed_mps) ** 2 * ddp
    return w.comfort_weight * (a_lat / style.lat_accel_mps2) ** 2 \
        + np.where(a_lat > MAX_LAT_ACCEL_MPS2, w.over_limit_cost, 0.0)


def _target_hysteresis_cost(lat: _LateralCandidates, bias_m: float, w: ExpertWeights) -> np.ndarray:
    """(K,): the change of the target offset from the previous plan's (from the bias without
    one), capped, plus a small cost for any new manoeuvre; continuing the plan is free."""
    previous = lat.previous_target_m if lat.previous_target_m is not None else bias_m
    c = w.retarget_weight_per_m * np.minimum(np.abs(lat.target_m - previous), w.retarget_cap_m) + w.new_manoeuvre_cost
    if lat.continued:
        c[0] = 0.0
    return c


def _side_cost(target_m: np.ndarray, bias_m: float, style: ExpertStyle) -> np.ndarray:
    """(K,): targets on the side (of the biased reference) the style does not prefer."""
    side = np.sign(np.round(target_m - bias_m, 2))  # -1 right of the biased reference, +1 left, 0 on it
    return style.weights.side_weight * np.maximum(0.0, -style.lateral_preference * side)


def _select(cost: np.ndarray) -> tuple[int, int]:
    """The cheapest (lateral, longitudinal) pair; the first in row-major order on a tie."""
    k, n = np.unravel_index(int(np.argmin(cost)), cost.shape)
    return k, n


class ExpertDriver:
    """Privileged lattice-planning expert (see the module docstring)."""

    name = "expert"
    needs_lidar = False

    def __init__(self, rng: np.random.Generator, style: ExpertStyle | None = None):
        self.rng = rng
        self.style = style if style is not None else ExpertStyle.sample(rng)

    # -- episode setup --------------------------------------------------------------------
    def reset(self, scenario: "Scenario") -> None:
        """Read the episode: route, layout (free-space grid), traffic; clear the plan."""
        self.params: VehicleParams = scenario.ego.params
        self.dt_s = scenario.world.control_dt_s
        self.route = scenario.route
        self.frame = scenario.route
        self.free = _free_grid(scenario, self.frame, self.params)
        self.follower = LqrPathFollower(self.params.wheelbase_m, dt_s=self.dt_s)
        self.v_des = float(min(scenario.ref_speed_mps * self.style.speed_factor, self.params.max_speed_mps))
        self.agents = [_Agent(a, a.vehicle, a.route, a.profile, a.vehicle.params.length_m / 2,
                              a.vehicle.params.width_m / 2, a.vehicle.params.centre_offset_m)
                       for a in scenario.traffic]
        self.taus = np.arange(1, int(round(HORIZON_S / PLAN_DT_S)) + 1) * PLAN_DT_S
        self._lat: _LateralPlan | None = None
        self._v_target: float | None = None
        self._v_next: float | None = None  # the plan's speed at the next tick

    # -- one tick -------------------------------------------------------------------------
    def act(self, obs: "Observation") -> Command:
        """Plan over the lattice from the current state (every tick) and track the choice."""
        start = self._start_state(obs)
        lat = self._lateral_candidates(start)
        v_top = self._top_speed_mps(start.v_mps)
        pred = self._predict_agents(obs.t_s, start.ego_xy, v_top)
        lon = self._longitudinal(start.v_mps, _follow_speeds(pred, start.phi_rad, v_top, self.style.weights))
        roll = self._rollout(start, lat, lon)
        terms = self._cost_terms(start, lat, lon, roll, pred)
        cost = terms.total()
        k, n = _select(cost)
        self._commit(start, lat, lon, k, n)
        delta, v_cmd = self._track(obs.ego, start, lon, n)
        return self._noise_and_limits(delta, v_cmd, obs.steering_rad)

    # -- start state ----------------------------------------------------------------------
    def _start_state(self, obs: "Observation") -> _StartState:
        """The ego's route coordinates, and the plan's start: the previous plan's speed and
        lateral state (so that the plan is smooth from tick to tick), each unless the car has
        left it, else the measurement."""
        st = obs.ego
        ego_xy = np.array([st.x_m, st.y_m])
        proj = self.route.project(ego_xy)
        e_psi = float(wrap_angle(st.phi_rad - proj.heading_rad))
        v0 = self._start_speed(max(float(st.v_mps), 0.0))
        d0, p0, q0 = self._lateral_start(proj, e_psi, obs.steering_rad)
        return _StartState(ego_xy, st.phi_rad, proj.s_m, v0, d0, p0, q0)

    def _start_speed(self, v_meas_mps: float) -> float:
        """The previous plan's speed at this tick, unless the measured speed is off by
        ``plan_speed_reset_mps`` or more."""
        if self._v_next is not None and abs(self._v_next - v_meas_mps) < self.style.weights.plan_speed_reset_mps:
            return self._v_next
        return v_meas_mps

    def _lateral_start(self, proj, e_psi_rad: float, steering_rad: float) -> tuple[float, float, float]:
        """(d, d', d'') where the plan starts: the previous plan's at the current arc length,
        unless the measured offset is more than ``REPLAN_RESET_M`` away (then the plan is
        dropped); else from the measured offset, heading error and steering curvature."""
        if self._lat is not None:
            d0, p0, q0 = self._lat.state(proj.s_m)
            if abs(d0 - proj.lateral_m) > REPLAN_RESET_M:
                self._lat = None  # the car has left the plan
            else:
                return d0, p0, q0
        return (proj.lateral_m, float(np.tan(e_psi_rad)),
                float(np.tan(steering_rad) / self.params.wheelbase_m - proj.curvature_1pm))

    # -- candidates -----------------------------------------------------------------------
    def _lateral_targets(self, start: _StartState) -> np.ndarray:
        """The target offsets (the fixed ones and the style's bias) whose body centre is free
        a little ahead (``target_check_time_s`` at the current speed plus
        ``target_check_extra_m``); the current offset if none is."""
        w = self.style.weights
        targets = np.unique(np.concatenate([LATERAL_TARGETS_M, [self.style.lane_bias_m]]))
        row = int(np.clip(round((start.s_m + self.params.centre_offset_m + w.target_check_time_s * start.v_mps
                                 + w.target_check_extra_m) / GRID_DS_M), 0, len(self.free) - 1))
        cols = np.clip(np.round((targets + GRID_DMAX_M) / GRID_DD_M).astype(int), 0, self.free.shape[1] - 1)
        ok = self.free[row, cols] & (np.abs(targets) <= GRID_DMAX_M - w.target_edge_margin_m)
        return targets[ok] if ok.any() else np.array([start.d_m])

    def _lateral_candidates(self, start: _StartState) -> _LateralCandidates:
        """Every free target offset at each of the three ramp lengths, preceded by the
        previous plan continued (its target over its remaining length) when there is one."""
        targets = self._lateral_targets(start)
        ramps = _ramp_lengths_m(start.v_mps, self.style)
        lat_t = np.repeat(targets, len(ramps))
        lat_L = np.tile(ramps, len(targets))
        continued, previous_target = False, None
        if self._lat is not None:
            rem = self._lat.s_start_m + self._lat.length_m - start.s_m
            lat_t = np.concatenate([[self._lat.target_m], lat_t])
            lat_L = np.concatenate([[max(rem, self.style.weights.continued_ramp_min_m)], lat_L])
            continued, previous_target = True, self._lat.target_m
        coef = _quintic(start.d_m, start.slope, start.d2_1pm, lat_t, lat_L)  # (K, 6)
        return _LateralCandidates(lat_t, lat_L, coef, continued, previous_target)

    def _top_speed_mps(self, v0_mps: float) -> float:
        """The fastest the plan can go (the top speed target, or the current speed), plus a
        margin: the reach for predictions and the bound on speeds worth following."""
        return max(self.v_des * SPEED_FRACTIONS[-1], v0_mps) + self.style.weights.top_speed_margin_mps

    def _longitudinal(self, v0: float, follow_speeds: list[float]) -> _LongitudinalCandidates:
        """The speed candidates (see ``_speed_targets``) and their profiles over the horizon."""
        vt, acc, hard = _speed_targets(v0, self.v_des, self.params.max_speed_mps, follow_speeds, self.style)
        v, s = _speed_profiles(v0, vt, acc, self.taus)
        return _LongitudinalCandidates(v, s, vt, acc, hard)

    # -- predictions ----------------------------------------------------------------------
    def _predict_agents(self, t_s: float, ego_xy: np.ndarray, reach_mps: float) -> _Prediction | None:
        """The footprints over the horizon of the vehicles that can come near the ego: each
        one's scripted future shifted along its path to start where it is, with its measured
        lateral and heading errors decaying (None if no vehicle is near)."""
        w = self.style.weights
        taus = self.taus
        cx, cy, hh, hl, hw, speeds, heads = [], [], [], [], [], [], []
        for ag in self.agents:
            st = ag.vehicle.state()
            xy = np.array([st.x_m, st.y_m])
            reach_m = (reach_mps + ag.vehicle.params.max_speed_mps) * HORIZON_S + w.agent_reach_extra_m
            if np.hypot(*(xy - ego_xy)) > reach_m:
                continue  # cannot meet within the horizon
            # The scripted future, shifted along its path to start where the agent is now.
            proj = ag.route.project(xy)
            shift = proj.s_m - float(ag.profile.distance(t_s))
            pts = ag.traffic.planned_xy(t_s + taus, s0_m=shift)
            h = ag.route.heading_at(shift + ag.profile.distance(t_s + taus))
            # Tracking-error correction: the measured lateral and heading errors decay.
            decay = np.exp(-taus / w.agent_error_decay_s)
            off = xy - ag.route.point_at(proj.s_m)
            e_psi = float(wrap_angle(st.phi_rad - proj.heading_rad))
            h = h + e_psi * decay
            x = pts[:, 0] + off[0] * decay + ag.centre_offset_m * np.cos(h)
            y = pts[:, 1] + off[1] * decay + ag.centre_offset_m * np.sin(h)
            dist = np.hypot(x - ego_xy[0], y - ego_xy[1])
            if np.all(dist > reach_mps * taus + w.agent_near_extra_m):
                continue
            cx.append(x), cy.append(y), hh.append(h)
            hl.append(ag.half_length_m), hw.append(ag.half_width_m)
            speeds.append(st.v_mps), heads.append(st.phi_rad)
        if not cx:
            return None
        return _Prediction(np.stack(cx, 1), np.stack(cy, 1), np.stack(hh, 1), np.array(hl), np.array(hw),
                           np.array(speeds), np.array(heads))

    # -- rollouts and costs ---------------------------------------------------------------
    def _rollout(self, start: _StartState, lat: _LateralCandidates, lon: _LongitudinalCandidates) -> _Rollout:
        """Every pair's body over the horizon: the lateral ramp evaluated at the longitudinal
        profile's arc lengths, on the reference route shifted along its normal."""
        sig = np.minimum(lon.s_m[None], lat.length_m[:, None, None])
        cK = lat.coef[:, None, None, :]
        d = _poly(cK, sig)
        dp = _poly(cK, sig, 1)
        s_abs = start.s_m + lon.s_m
        xr, yr, hr = self.frame.pose(s_abs)  # (N, T)
        sin_r, cos_r = np.sin(hr), np.cos(hr)
        heading = hr[None] + np.arctan(dp)
        co = self.params.centre_offset_m
        ch, sh = np.cos(heading), np.sin(heading)
        cx = xr[None] - d * sin_r[None] + co * ch
        cy = yr[None] + d * cos_r[None] + co * sh
        return _Rollout(d, s_abs, sin_r, cos_r, ch, sh, cx, cy)

    def _static_violations(self, roll: _Rollout) -> np.ndarray:
        """(K, N, T): the body centre is outside the free grid (a straight-road approximation
        of its lateral offset)."""
        co = self.params.centre_offset_m
        d_c = roll.d_m + co * roll.sin_body * roll.cos_route[None] - co * roll.cos_body * roll.sin_route[None]
        si = np.clip(np.round((roll.s_abs_m + co) / GRID_DS_M).astype(int), 0, len(self.free) - 1)
        di = np.round((d_c + GRID_DMAX_M) / GRID_DD_M).astype(int)
        inside = (di >= 0) & (di < self.free.shape[1])
        return ~(self.free[np.broadcast_to(si[None], di.shape), np.clip(di, 0, self.free.shape[1] - 1)] & inside)

    def _cost_terms(self, start: _StartState, lat: _LateralCandidates, lon: _LongitudinalCandidates,
                    roll: _Rollout, pred: _Prediction | None) -> _CostTerms:
        """Every cost term of every pair (see the term functions)."""
        style, w = self.style, self.style.weights
        K, N = len(lat.target_m), len(lon.target_mps)
        horizon_w = _horizon_weights(self.taus)
        big = np.zeros((K, N))
        soft = np.zeros((K, N))
        big += _static_cost(self._static_violations(roll), horizon_w, w)
        if pred is not None:
            sep_ue, sep_ve, gap = _body_gaps(roll, pred, self.params)
            v_rel = _relative_speeds(pred, start.v_mps, start.phi_rad)
            big += _clearance_cost(gap, v_rel, self.taus, horizon_w, style)
            soft += _proximity_cost(sep_ue, sep_ve, v_rel, lon.v_mps, style)
        v_norm = max(self.v_des, w.speed_norm_min_mps)
        c_speed = _speed_cost(lon.v_mps, self.v_des, v_norm, w)
        c_acc = _accel_cost(lon, start.v_mps, style)
        if self._v_target is not None:
            c_acc = c_acc + _speed_hysteresis_cost(lon.target_mps, self._v_target, v_norm, w)
        bias = style.lane_bias_m
        return _CostTerms(big=big, soft=soft, lat=_lateral_offset_cost(roll.d_m, lat.target_m, bias, w),
                          speed=c_speed, acc=c_acc, comf=_lateral_comfort_cost(lat, start.v_mps, style),
                          hyst=_target_hysteresis_cost(lat, bias, w), side=_side_cost(lat.target_m, bias, style))

    # -- commit and track -----------------------------------------------------------------
    def _commit(self, start: _StartState, lat: _LateralCandidates, lon: _LongitudinalCandidates,
                k: int, n: int) -> None:
        """Keep the chosen pair as the plan: its lateral ramp (started here) and target speed."""
        self._lat = _LateralPlan(start.s_m, float(lat.length_m[k]), lat.coef[k].copy(), float(lat.target_m[k]))
        self._v_target = float(lon.target_mps[n])

    def _planned_path(self, start: _StartState) -> Route:
        """The plan's path: the reference route shifted by the plan's offsets, from a little
        behind the ego to beyond the horizon's distance."""
        w = self.style.weights
        ahead = max(w.path_ahead_min_m, start.v_mps * HORIZON_S + w.path_ahead_extra_m)
        s_path = start.s_m + np.arange(-w.path_behind_m, ahead, w.path_step_m)
        d_path = self._lat.offsets(s_path)
        xp, yp, hp = self.frame.pose(s_path)
        return Route(np.stack([xp - d_path * np.sin(hp), yp + d_path * np.cos(hp)], 1))

    def _track(self, ego: "EgoState", start: _StartState, lon: _LongitudinalCandidates,
               n: int) -> tuple[float, float]:
        """(steering, speed) that follow the plan: ``LqrPathFollower`` steering on the planned
        path, and the chosen speed profile one tick ahead (kept as the next tick's start)."""
        delta = self.follower.steer(ego, self._planned_path(start))
        v0, vt = start.v_mps, lon.target_mps[n]
        a_n = float(lon.accel_mps2[n])
        t_r = abs(vt - v0) / abs(a_n) if a_n != 0 else 0.0
        v_cmd = v0 + a_n * min(self.dt_s, t_r)
        self._v_next = v_cmd
        return delta, v_cmd

    def _noise_and_limits(self, delta: float, v_cmd: float, steering_rad: float) -> Command:
        """The command: the style's noise added (steering, then speed above
        ``speed_noise_min_mps``), then the vehicle's steering rate, steering and speed limits."""
        style, p = self.style, self.params
        if style.command_noise > 0:
            delta += float(self.rng.normal(0.0, style.steer_noise_rad))
            v_cmd += float(self.rng.normal(0.0, style.speed_noise_mps)) * (v_cmd > style.weights.speed_noise_min_mps)
        step = p.max_steer_rate_radps * self.dt_s
        delta = float(np.clip(delta, steering_rad - step, steering_rad + step))
        delta = float(np.clip(delta, -p.max_steer_rad, p.max_steer_rad))
        v_cmd = float(np.clip(v_cmd, p.min_speed_mps, p.max_speed_mps))
        return Command(v_cmd, delta)


__all__ = ["ExpertDriver", "ExpertStyle", "ExpertWeights"]
