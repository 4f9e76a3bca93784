"""Other participants: racecars following a path and a speed profile through a simple
feedback loop (the paper: "controlled using a simple feedback loop").

Lateral: LQR on the kinematic path-error model linearised at the current speed,
``d/dt [e_y, e_psi] = [[0, v], [0, 0]] [e_y, e_psi] + [0, v / L] delta`` (python-control
``lqr``), plus curvature feed-forward ``atan(L * kappa)``. Longitudinal: PI on speed error.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from .route import Route, wrap_angle
from .state import Command, EgoState
from .vehicle import Vehicle


@dataclass(frozen=True)
class SpeedProfile:
    """Piecewise-linear speed over time, constant before the first and after the last knot.

    t_s, v_mps: (K,) knots, t_s strictly increasing.
    """

    t_s: tuple[float, ...]
    v_mps: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.t_s) != len(self.v_mps) or len(self.t_s) < 1 or self.t_s[0] != 0.0 \
                or np.any(np.diff(self.t_s) <= 0):
            raise ValueError(f"speed profile knots must start at t=0 and increase: "
                             f"t={self.t_s} v={self.v_mps}")

    @classmethod
    def constant(cls, v_mps: float) -> "SpeedProfile":
        return cls((0.0,), (float(v_mps),))

    @classmethod
    def ramp(cls, v0_mps: float, v1_mps: float, accel_mps2: float, t_start_s: float = 0.0) -> "SpeedProfile":
        """Hold ``v0`` until ``t_start_s``, then change to ``v1`` at ``|accel_mps2|``."""
        dur = abs(v1_mps - v0_mps) / abs(accel_mps2) if v1_mps != v0_mps else 1e-3
        if t_start_s <= 0:
            return cls((0.0, dur), (float(v0_mps), float(v1_mps)))
        return cls((0.0, t_start_s, t_start_s + dur), (float(v0_mps), float(v0_mps), float(v1_mps)))

    def speed(self, t_s: float | np.ndarray) -> np.ndarray:
        return np.interp(t_s, self.t_s, self.v_mps)

    def distance(self, t_s: float | np.ndarray) -> np.ndarray:
        """Arc length travelled from t=0 to ``t_s`` (exact for the piecewise-linear profile)."""
        t = np.asarray(self.t_s, float)
        v = np.asarray(self.v_mps, float)
        cum = np.concatenate([[0.0], np.cumsum(np.diff(t) * (v[1:] + v[:-1]) / 2)])
        tq = np.maximum(np.asarray(t_s, float), 0.0)
        i = np.searchsorted(t, tq, side="right") - 1
        return cum[i] + (tq - t[i]) * (v[i] + self.speed(tq)) / 2


class LqrPathFollower:
    """Tracks a route at a speed: LQR steering (gains scheduled over speed) and PI speed."""

    def __init__(self, wheelbase_m: float, *, q_lateral: float = 1.0, q_heading: float = 8.0,
                 r_steer: float = 4.0, r_speed_ref_mps: float = 4.0, kp_speed: float = 0.5,
                 ki_speed: float = 0.2, dt_s: float = 0.1, max_speed_mps: float = 25.0):
        self.wheelbase_m = wheelbase_m
        self.dt_s = dt_s
        self.kp_speed = kp_speed
        self.ki_speed = ki_speed
        self._speeds = np.arange(1.0, max_speed_mps + 1.0, 1.0)
        gains = []
        for v in self._speeds:
            A = np.array([[0.0, v], [0.0, 0.0]])
            B = np.array([[0.0], [v / wheelbase_m]])
            # Steering cost grows as v^4 above r_speed_ref_mps: it bounds the lateral
            # acceleration asked per metre of error, so the steering-rate limit does not
            # saturate the loop (with a constant cost it diverges from a 1 m offset at 8 m/s).
            r = r_steer * max(1.0, v / r_speed_ref_mps) ** 4
            K, _, _ = control.lqr(A, B, np.diag([q_lateral, q_heading]), np.array([[r]]))
            gains.append(np.asarray(K).ravel())
        self._gains = np.array(gains)  # (V, 2)
        self._integral = 0.0

    def gains(self, v_mps: float) -> np.ndarray:
        """LQR gains ``[k_y, k_psi]`` at speed ``v_mps``, shape (2,)."""
        return np.array([np.interp(abs(v_mps), self._speeds, self._gains[:, i]) for i in range(2)])

    def steer(self, state: EgoState, route: Route) -> float:
        proj = route.project(np.array([state.x_m, state.y_m]))
        e_psi = float(wrap_angle(state.phi_rad - proj.heading_rad))
        k = self.gains(state.v_mps)
        # Curvature a short way ahead compensates the steering-rate lag.
        kappa = float(np.interp(proj.s_m + 0.3 * max(state.v_mps, 0.0), route.s, route.curvature))
        return float(np.arctan(self.wheelbase_m * kappa) - k[0] * proj.lateral_m - k[1] * e_psi)

    def speed(self, state: EgoState, v_ref_mps: float) -> float:
        err = v_ref_mps - state.v_mps
        # Conditional integration: while far off (accelerating under the rate limit) the
        # integral would only wind up and overshoot.
        if abs(err) < 1.0:
            self._integral = float(np.clip(self._integral + err * self.dt_s, -5.0, 5.0))
        if v_ref_mps <= 0.0:
            self._integral = 0.0
            return 0.0
        return v_ref_mps + self.kp_speed * err + self.ki_speed * self._integral

    def command(self, state: EgoState, route: Route, v_ref_mps: float) -> Command:
        return Command(self.speed(state, v_ref_mps), self.steer(state, route))


@dataclass
class TrafficAgent:
    """A non-reactive participant: drives ``route`` with ``profile``'s speed over time."""

    vehicle: Vehicle
    route: Route
    profile: SpeedProfile
    follower: LqrPathFollower
    role: str = "traffic"

    def update(self, t_s: float) -> None:
        state = self.vehicle.state()
        v_ref = float(self.profile.speed(t_s))
        if self.route.project(np.array([state.x_m, state.y_m])).s_m >= self.route.length_m - 1.0:
            v_ref = 0.0  # end of its path: stop there
        self.vehicle.set_command(self.follower.command(state, self.route, v_ref))

    def planned_xy(self, t_s: np.ndarray, s0_m: float = 0.0) -> np.ndarray:
        """Where the script puts this agent at times ``t_s`` (T,), (T, 2): privileged
        knowledge for expert drivers and for scenario design."""
        return self.route.point_at(s0_m + self.profile.distance(t_s))
