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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sim_pybullet.route import Route, wrap_angle
from sim_pybullet.state import Command
from sim_pybullet.traffic import LqrPathFollower
from sim_pybullet.vehicle import VehicleParams

if TYPE_CHECKING:
    from sim_pybullet.runner import Observation
    from sim_pybullet.scenarios.base import Scenario
    from sim_pybullet.traffic import TrafficAgent

# Planner constants (not style-dependent).
HORIZON_S = 5.0
PLAN_DT_S = 0.2
HARD_DECEL_MPS2 = 5.5  # emergency braking (the vehicle limit is 6 m/s^2)
LATERAL_TARGETS_M = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.75, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
SPEED_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.75, 0.9, 1.0, 1.15)
ROAD_MARGIN_M = 0.25  # body to paved edge
STATIC_MARGIN_M = 0.4  # body to static boxes
GRID_DS_M = 0.5
GRID_DD_M = 0.1
GRID_DMAX_M = 8.0
MAX_LAT_ACCEL_MPS2 = 5.0  # lateral manoeuvres above this are not considered
REPLAN_RESET_M = 0.6  # re-initialise the lateral plan from the measurement beyond this error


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
    lane_bias_m: where in the lane it likes to drive, positive left of the reference.
    """

    aggressiveness: float = 0.5
    preferred_gap_m: float = 1.3
    speed_factor: float = 1.0
    command_noise: float = 0.0
    lateral_preference: float = 0.0
    headway_s: float = 1.2
    lane_change_time_s: float = 3.0
    lane_bias_m: float = 0.0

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


class _RouteFrame:
    """Poses along a route by arc length, extrapolated straight beyond both ends."""

    def __init__(self, route: Route):
        self.s = route.s
        self.x = route.points[:, 0]
        self.y = route.points[:, 1]
        self.h = np.unwrap(route.heading)
        self.length_m = route.length_m

    def pose(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sc = np.clip(s_m, 0.0, self.length_m)
        h = np.interp(sc, self.s, self.h)
        extra = s_m - sc
        x = np.interp(sc, self.s, self.x) + extra * np.cos(h)
        y = np.interp(sc, self.s, self.y) + extra * np.sin(h)
        return x, y, h


def _free_grid(scenario: "Scenario", frame: _RouteFrame, params: VehicleParams) -> np.ndarray:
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


class ExpertDriver:
    """Privileged lattice-planning expert (see the module docstring)."""

    name = "expert"
    needs_lidar = False

    def __init__(self, rng: np.random.Generator, style: ExpertStyle | None = None):
        self.rng = rng
        self.style = style if style is not None else ExpertStyle.sample(rng)
        self.debug = False  # keep the last tick's cost terms in ``debug_terms``
        self.debug_terms: dict | None = None
        self.last_choice: dict | None = None  # the chosen manoeuvre of the last tick

    # -- episode setup --------------------------------------------------------------------
    def reset(self, scenario: "Scenario") -> None:
        """Read the episode: route, layout (free-space grid), traffic; clear the plan."""
        self.params: VehicleParams = scenario.ego.params
        self.dt_s = scenario.world.control_dt_s
        self.route = scenario.route
        self.frame = _RouteFrame(scenario.route)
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
        self.last_choice: dict | None = None

    # -- predictions ----------------------------------------------------------------------
    def _predict_agents(self, t_s: float, ego_xy: np.ndarray, reach_mps: float):
        """Centres (T, M), headings (T, M), half sizes (M,) and current speeds of the agents
        that can come near the ego within the horizon."""
        taus = self.taus
        cx, cy, hh, hl, hw, speeds, heads = [], [], [], [], [], [], []
        for ag in self.agents:
            st = ag.vehicle.state()
            xy = np.array([st.x_m, st.y_m])
            if np.hypot(*(xy - ego_xy)) > (reach_mps + ag.vehicle.params.max_speed_mps) * HORIZON_S + 10.0:
                continue  # cannot meet within the horizon
            # The scripted future, shifted along its path to start where the agent is now.
            proj = ag.route.project(xy)
            shift = proj.s_m - float(ag.profile.distance(t_s))
            pts = ag.traffic.planned_xy(t_s + taus, s0_m=shift)
            h = ag.route.heading_at(shift + ag.profile.distance(t_s + taus))
            # Tracking-error correction: the measured lateral and heading errors decay.
            decay = np.exp(-taus / 1.5)
            off = xy - ag.route.point_at(proj.s_m)
            e_psi = float(wrap_angle(st.phi_rad - proj.heading_rad))
            h = h + e_psi * decay
            x = pts[:, 0] + off[0] * decay + ag.centre_offset_m * np.cos(h)
            y = pts[:, 1] + off[1] * decay + ag.centre_offset_m * np.sin(h)
            dist = np.hypot(x - ego_xy[0], y - ego_xy[1])
            if np.all(dist > reach_mps * taus + 12.0):
                continue
            cx.append(x), cy.append(y), hh.append(h)
            hl.append(ag.half_length_m), hw.append(ag.half_width_m)
            speeds.append(st.v_mps), heads.append(st.phi_rad)
        if not cx:
            return None
        return (np.stack(cx, 1), np.stack(cy, 1), np.stack(hh, 1), np.array(hl), np.array(hw),
                np.array(speeds), np.array(heads))

    # -- the planner ----------------------------------------------------------------------
    def _longitudinal(self, v0: float, follow_speeds: list[float]):
        """Speed and distance profiles (N, T), target speeds (N,), accelerations (N,), hard (N,)."""
        style = self.style
        vmax = self.params.max_speed_mps
        targets = [min(f * self.v_des, vmax) for f in SPEED_FRACTIONS] + \
            [float(np.clip(v, 0.0, vmax)) for v in follow_speeds] + [v0]
        vt, acc, hard = [], [], []
        for v in targets:
            if abs(v - v0) < 1e-6:
                vt.append(v0), acc.append(0.0), hard.append(False)
            else:
                vt.append(v), acc.append(style.accel_mps2 if v > v0 else -style.decel_mps2), hard.append(False)
        for v in [0.0] + [float(np.clip(v, 0.0, vmax)) for v in follow_speeds]:
            if v < v0 - 0.5:
                vt.append(v), acc.append(-HARD_DECEL_MPS2), hard.append(True)
        vt, acc, hard = np.array(vt), np.array(acc), np.array(hard)
        # Deduplicate (target, accel) pairs.
        key = np.round(vt, 2) * 100 + acc
        _, idx = np.unique(key, return_index=True)
        idx.sort()
        vt, acc, hard = vt[idx], acc[idx], hard[idx]
        t = self.taus[None]
        a = acc[:, None]
        t_r = np.where(a != 0, np.abs(vt[:, None] - v0) / np.where(a != 0, np.abs(a), 1.0), 0.0)
        tt = np.minimum(t, t_r)
        v = v0 + a * tt
        s = v0 * tt + 0.5 * a * tt ** 2 + vt[:, None] * (t - tt)
        return v, s, vt, acc, hard

    def act(self, obs: "Observation") -> Command:
        """Plan over the lattice from the current state (every tick) and track the choice."""
        st, p, style = obs.ego, self.params, self.style
        ego_xy = np.array([st.x_m, st.y_m])
        proj = self.route.project(ego_xy)
        s0, d_meas = proj.s_m, proj.lateral_m
        e_psi = float(wrap_angle(st.phi_rad - proj.heading_rad))
        v_meas = max(float(st.v_mps), 0.0)
        # Longitudinal start state: the previous plan's speed, unless the car has left it.
        v0 = self._v_next if self._v_next is not None and abs(self._v_next - v_meas) < 1.0 else v_meas

        # Lateral start state: the previous plan's, unless the car has left it.
        if self._lat is not None:
            d0, p0, q0 = self._lat.state(s0)
            if abs(d0 - d_meas) > REPLAN_RESET_M:
                self._lat = None
        if self._lat is None:
            d0, p0 = d_meas, float(np.tan(e_psi))
            q0 = float(np.tan(obs.steering_rad) / p.wheelbase_m - proj.curvature_1pm)

        # Lateral candidates: target offsets x ramp lengths, plus the previous plan continued.
        v_ramp = max(v0, 3.0)
        ramps = np.array([max(v_ramp * 1.8, 10.0), max(v_ramp * style.lane_change_time_s, 14.0),
                          max(v_ramp * style.lane_change_time_s * 1.5, 22.0)])
        targets = np.unique(np.concatenate([LATERAL_TARGETS_M, [style.lane_bias_m]]))
        # Targets that are off the road a little ahead are dropped.
        row = int(np.clip(round((s0 + p.centre_offset_m + 2.0 * v0 + 10.0) / GRID_DS_M), 0, len(self.free) - 1))
        cols = np.clip(np.round((targets + GRID_DMAX_M) / GRID_DD_M).astype(int), 0, self.free.shape[1] - 1)
        ok = self.free[row, cols] & (np.abs(targets) <= GRID_DMAX_M - 0.5)
        targets = targets[ok] if ok.any() else np.array([d0])
        lat_t = np.repeat(targets, len(ramps))
        lat_L = np.tile(ramps, len(targets))
        prev = 0
        if self._lat is not None:
            rem = self._lat.s_start_m + self._lat.length_m - s0
            lat_t = np.concatenate([[self._lat.target_m], lat_t])
            lat_L = np.concatenate([[max(rem, 6.0)], lat_L])
            prev = 1
        coef = _quintic(d0, p0, q0, lat_t, lat_L)  # (K, 6)
        K = len(lat_t)

        # Agents and longitudinal candidates.
        v_top = max(self.v_des * SPEED_FRACTIONS[-1], v0) + 0.5
        pred = self._predict_agents(obs.t_s, ego_xy, v_top)
        follow = []
        if pred is not None:
            for v_a, h_a in zip(pred[5], pred[6]):
                if np.cos(wrap_angle(h_a - st.phi_rad)) > 0.7 and 0.3 < v_a < v_top:
                    follow.append(float(v_a))
        v_lon, s_lon, vt, acc, hard = self._longitudinal(v0, follow)
        N = len(vt)

        # Rollouts: (K, N, T).
        sig = np.minimum(s_lon[None], lat_L[:, None, None])
        cK = coef[:, None, None, :]
        d = _poly(cK, sig)
        dp = _poly(cK, sig, 1)
        s_abs = s0 + s_lon
        xr, yr, hr = self.frame.pose(s_abs)  # (N, T)
        sin_r, cos_r = np.sin(hr), np.cos(hr)
        heading = hr[None] + np.arctan(dp)
        co = p.centre_offset_m
        ch, sh = np.cos(heading), np.sin(heading)
        cx = xr[None] - d * sin_r[None] + co * ch
        cy = yr[None] + d * cos_r[None] + co * sh

        # Static: body centre in the free grid.
        d_c = d + co * sh * cos_r[None] - co * ch * sin_r[None]  # lateral of the centre (straight approx.)
        si = np.clip(np.round((s_abs + co) / GRID_DS_M).astype(int), 0, len(self.free) - 1)
        di = np.round((d_c + GRID_DMAX_M) / GRID_DD_M).astype(int)
        inside = (di >= 0) & (di < self.free.shape[1])
        static_bad = ~(self.free[np.broadcast_to(si[None], di.shape), np.clip(di, 0, self.free.shape[1] - 1)] & inside)

        big = np.zeros((K, N))
        soft = np.zeros((K, N))
        horizon_w = (HORIZON_S - self.taus + PLAN_DT_S) / HORIZON_S  # earlier violations weigh more

        def first_weight(bad: np.ndarray) -> np.ndarray:
            any_bad = bad.any(-1)
            first = np.argmax(bad, -1)
            return np.where(any_bad, 1.0 + horizon_w[first], 0.0)

        big += 1e5 * first_weight(static_bad)

        if pred is not None:
            ax, ay, ah, a_hl, a_hw = pred[:5]
            dx = ax - cx[..., None]  # (K, N, T, M)
            dy = ay - cy[..., None]
            ce, se = ch[..., None], sh[..., None]
            ca, sa = np.cos(ah), np.sin(ah)
            cD = np.abs(ce * ca + se * sa)
            sD = np.abs(se * ca - ce * sa)
            hl, hw = p.length_m / 2, p.width_m / 2
            sep_ue = np.abs(dx * ce + dy * se) - hl - (a_hl * cD + a_hw * sD)
            sep_ve = np.abs(dy * ce - dx * se) - hw - (a_hl * sD + a_hw * cD)
            sep_ua = np.abs(dx * ca + dy * sa) - a_hl - (hl * cD + hw * sD)
            sep_va = np.abs(dy * ca - dx * sa) - a_hw - (hl * sD + hw * cD)
            gap = np.maximum(np.maximum(sep_ue, sep_ve), np.maximum(sep_ua, sep_va))
            # Relative speed (now) of each agent: faster encounters get wider margins.
            v_a, h_a = pred[5], pred[6]
            v_rel = np.hypot(v_a * np.cos(h_a) - v0 * np.cos(st.phi_rad), v_a * np.sin(h_a) - v0 * np.sin(st.phi_rad))
            margin = (style.margin_m + 0.04 * self.taus)[:, None] + 0.015 * v_rel  # (T, M)
            big += 1e6 * first_weight((gap < 0.05).any(-1)) + 1e4 * first_weight((gap < margin).any(-1))
            # Soft: inside the preferred zone (lateral gap, or headway along the ego's axis).
            pref_lat = style.preferred_gap_m * (1.0 + 0.05 * v_rel)
            pref_long = style.preferred_gap_m + style.headway_s * v_lon[None, :, :, None]
            viol = np.minimum((pref_long - sep_ue) / pref_long, (pref_lat - sep_ve) / pref_lat)
            viol = np.clip(viol, 0.0, 1.5)
            soft += 3.0 * (viol ** 2).sum((-1, -2)) * PLAN_DT_S

        # Costs.
        v_des = max(self.v_des, 1.0)
        c_speed = 12.0 * np.mean(((v_lon - self.v_des) / v_des) ** 2, -1)  # (N,)
        t_change = np.where(acc != 0, np.abs(vt - v0) / np.maximum(np.abs(acc), 1e-9), 0.0)
        c_acc = 0.5 * (acc / style.accel_mps2) ** 2 * np.minimum(t_change, HORIZON_S) / HORIZON_S \
            + np.where(hard, 3.0, 0.0)
        if self._v_target is not None:
            c_acc = c_acc + 0.5 * ((vt - self._v_target) / v_des) ** 2
        bias = style.lane_bias_m
        c_lat = 0.04 * np.mean((d - bias) ** 2, -1) + 0.01 * (lat_t[:, None] - bias) ** 2  # (K, N)
        # Lateral comfort: the peak of d'' along the ramp, at the current speed.
        sig_s = np.linspace(0.0, 1.0, 9)[None] * lat_L[:, None]
        ddp = np.abs(_poly(coef[:, None, :], sig_s, 2)).max(-1)  # (K,)
        a_lat = max(v0, 2.0) ** 2 * ddp
        c_comf = 0.2 * (a_lat / style.lat_accel_mps2) ** 2 + np.where(a_lat > MAX_LAT_ACCEL_MPS2, 1e3, 0.0)
        prev_target = self._lat.target_m if self._lat is not None else bias
        c_hyst = 0.1 * np.minimum(np.abs(lat_t - prev_target), 1.0) + 0.03
        if prev:
            c_hyst[0] = 0.0
        c_side = 0.1 * np.maximum(0.0, -style.lateral_preference * np.sign(np.round(lat_t - bias, 2)))
        cost = (big + soft + c_lat + c_speed[None] + c_acc[None] + (c_comf + c_hyst + c_side)[:, None])
        k, n = np.unravel_index(int(np.argmin(cost)), cost.shape)
        if self.debug:
            self.debug_terms = dict(cost=cost, big=big, soft=soft, lat=c_lat, speed=c_speed, acc=c_acc, comf=c_comf,
                                    hyst=c_hyst, side=c_side, lat_t=lat_t, lat_L=lat_L, vt=vt, accel=acc)

        # Commit the choice.
        self._lat = _LateralPlan(s0, float(lat_L[k]), coef[k].copy(), float(lat_t[k]))
        self._v_target = float(vt[n])
        self.last_choice = {"target_m": float(lat_t[k]), "ramp_m": float(lat_L[k]), "v_target": float(vt[n]),
                            "accel": float(acc[n]), "cost": float(cost[k, n]), "big": float(big[k, n])}

        # Track: the reference route shifted by the plan's offsets.
        ahead = max(25.0, v0 * HORIZON_S + 10.0)
        s_path = s0 + np.arange(-4.0, ahead, 1.0)
        d_path = self._lat.offsets(s_path)
        xp, yp, hp = self.frame.pose(s_path)
        path = Route(np.stack([xp - d_path * np.sin(hp), yp + d_path * np.cos(hp)], 1))
        delta = self.follower.steer(st, path)
        a_n = float(acc[n])
        t_r = abs(vt[n] - v0) / abs(a_n) if a_n != 0 else 0.0
        v_cmd = v0 + a_n * min(self.dt_s, t_r)
        self._v_next = v_cmd

        # Style noise and the vehicle's limits.
        if style.command_noise > 0:
            delta += float(self.rng.normal(0.0, style.steer_noise_rad))
            v_cmd += float(self.rng.normal(0.0, style.speed_noise_mps)) * (v_cmd > 0.5)
        step = p.max_steer_rate_radps * self.dt_s
        delta = float(np.clip(delta, obs.steering_rad - step, obs.steering_rad + step))
        delta = float(np.clip(delta, -p.max_steer_rad, p.max_steer_rad))
        v_cmd = float(np.clip(v_cmd, p.min_speed_mps, p.max_speed_mps))
        return Command(v_cmd, delta)


__all__ = ["ExpertDriver", "ExpertStyle"]
