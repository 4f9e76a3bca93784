"""Constrained nonlinear MPC on the kinematic Ackermann model (paper, eq. 2).

The model is ``observenet.dynamics``' (state ``z = [x, y, v, phi]``, inputs ``u = [a, delta]``,
wheelbase ``L``), written again in CasADi symbols for the solver: the paper's eq. 2 writes it as
one explicit-Euler step with a ``1`` in the speed row; the speed changes with the commanded
acceleration here, so the controller can plan a speed profile. The model is discretised with one RK4 step per MPC step (``dt_s``, 0.1 s = the control
tick) over ``horizon_steps`` (20) steps, and solved by direct multiple shooting with IPOPT.

Optimal control problem, ``k = 0..N-1`` for inputs and ``k = 1..N`` for states::

    min  sum_k  w_lat e_lat,k^2 + w_lon e_lon,k^2 + w_heading (phi_k - phi_ref,k)^2
              + w_speed (v_k - v_ref,k)^2                      (x terminal_factor at k = N)
       + sum_k  w_accel a_k^2 + w_steer delta_k^2
              + w_jerk ((a_k - a_{k-1}) / dt)^2 + w_steer_rate ((delta_k - delta_{k-1}) / dt)^2
    s.t. z_0 = measured state,   z_{k+1} = RK4(z_k, u_k),
         v_min <= v_k <= v_max,   -decel <= a_k <= accel,   |delta_k| <= delta_max,
         |delta_k - delta_{k-1}| <= steer_rate * dt,   with delta_{-1} = the steering applied now.

``e_lat``/``e_lon`` are the position error resolved across/along the reference heading, so the
cross-track error (the paper's ``e_ct``) can be weighted more than the lag along the path. The
heading error needs no wrapping in the NLP: the reference headings are unwrapped along the
horizon and shifted by a multiple of 2 pi to lie within pi of the measured heading before each
solve, and the predicted heading is continuous from the measured one, so there is no 2 pi jump.
``a_{-1}`` is the acceleration this controller applied last tick (0 after ``reset``): the rate
penalties are the paper's smoothness metrics ``e_a``, ``e_delta`` (eq. 11) divided by ``dt``.

The command is ``Command(v_mps = v_1 = v_0 + a_0 dt, delta_rad = delta_0)``: the simulator's
vehicle takes a target speed and a steering angle.

The NLP is built once in ``NMPC.__init__`` and reused with parameters (measured state, applied
steering and acceleration, reference along the horizon). Every solve warm-starts from the
previous plan shifted by one step, primal and dual variables (IPOPT ``warm_start_init_point``).

Failures are never silent: when IPOPT does not report success (or the inputs are not finite, or
the solution is not finite), the controller applies the next step of the last good plan
(``fallback='shifted'``); once that plan is used up (``horizon_steps - 1`` failed ticks in a row)
it brakes at ``brake_decel_mps2`` holding the applied steering (``fallback='brake'``). The solver
status is recorded in every result and ``fallback_count`` counts the fallback ticks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from sim_pybullet.state import Command, EgoState

from ..dynamics import VehicleLimits, ackermann_step

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
N_STATES = 4
N_INPUTS = 2


@dataclass(frozen=True)
class NMPCConfig:
    """NMPC horizon, cost weights and solver settings.

    Weights are per horizon step, chosen by Bryson's rule (weight = 1 / acceptable error^2,
    the acceptable error in brackets) and checked in closed loop on the nominal model (a 1 m
    offset, a 10 m lateral step, a R = 30 m circle; see docs/experiments/):

    - ``w_lateral_per_m2`` 4.0 (0.5 m): cross-track error is the main tracking objective;
      more overshoots, less converges slowly;
    - ``w_longitudinal_per_m2`` 0.25 (2 m): lag along the path matters less, the speed term
      keeps the timing; a strong pull towards a time-indexed point can make the car swerve
      when it is far ahead of or behind the reference;
    - ``w_heading_per_rad2`` 10.0 (0.3 rad): damps the lateral approach (less overshoot at
      the same convergence time; more slows convergence);
    - ``w_speed_per_mps2`` 1.0 (1 m/s);
    - ``w_accel_per_mps2_2`` 0.05 and ``w_steer_per_rad2`` 0.0: small input-magnitude terms; no
      steering magnitude penalty, because it would bias steady-state cornering (delta != 0);
    - ``w_jerk_per_mps3_2`` 0.02 (7 m/s^3) and ``w_steer_rate_per_radps2`` 1.0 (1 rad/s): the
      smoothness terms, the paper's ``e_a`` and ``e_delta`` divided by ``dt``;
    - ``terminal_factor`` 3.0: the last state's tracking terms count 3 x, a cheap stand-in for
      the cost-to-go beyond the 2 s horizon.

    Solver: IPOPT (MUMPS), ``tol`` 1e-6 with ``acceptable_tol`` 1e-4, ``max_iter`` 100 and
    ``max_solve_time_s`` 0.05 (half the 0.1 s tick, used for IPOPT's ``max_cpu_time`` and
    ``max_wall_time``, so a tick can never hang), ``print_level`` 0,
    ``print_time`` off, ``sb`` yes. ``warm_start_duals`` turns on IPOPT's
    ``warm_start_init_point`` with the shifted multipliers of the last good solve.
    ``brake_decel_mps2`` None brakes at the vehicle's maximum deceleration when no plan is left.
    """

    dt_s: float = 0.1
    horizon_steps: int = 20
    w_lateral_per_m2: float = 4.0
    w_longitudinal_per_m2: float = 0.25
    w_heading_per_rad2: float = 10.0
    w_speed_per_mps2: float = 1.0
    w_accel_per_mps2_2: float = 0.05
    w_steer_per_rad2: float = 0.0
    w_jerk_per_mps3_2: float = 0.02
    w_steer_rate_per_radps2: float = 1.0
    terminal_factor: float = 3.0
    max_iter: int = 100
    max_solve_time_s: float | None = 0.05  # None: bounded by max_iter only (reproducible)
    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    warm_start_duals: bool = True
    solver: str = "ipopt"  # or "sqpmethod" (CasADi SQP + qrqp; faster, no CPU-time bound)
    brake_decel_mps2: float | None = None
    # Extra IPOPT options as (name, value) pairs, e.g. (("linear_solver", "ma27"),).
    ipopt_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise ValueError(f"NMPCConfig.dt_s must be > 0, got {self.dt_s}")
        if int(self.horizon_steps) != self.horizon_steps or self.horizon_steps < 2:
            raise ValueError(f"NMPCConfig.horizon_steps must be an integer >= 2, "
                             f"got {self.horizon_steps}")
        for name in ("w_lateral_per_m2", "w_longitudinal_per_m2", "w_heading_per_rad2",
                     "w_speed_per_mps2", "w_accel_per_mps2_2", "w_steer_per_rad2",
                     "w_jerk_per_mps3_2", "w_steer_rate_per_radps2", "terminal_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"NMPCConfig.{name} must be finite and >= 0, got {value}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 0:
            raise ValueError(f"NMPCConfig.max_iter must be an integer >= 0, got {self.max_iter}")
        for name in ("max_solve_time_s", "tol", "acceptable_tol"):
            if name == "max_solve_time_s" and self.max_solve_time_s is None:
                continue
            if not getattr(self, name) > 0:
                raise ValueError(f"NMPCConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.solver not in ("ipopt", "sqpmethod"):
            raise ValueError(f"NMPCConfig.solver must be 'ipopt' or 'sqpmethod', got {self.solver!r}")
        if self.brake_decel_mps2 is not None and not self.brake_decel_mps2 > 0:
            raise ValueError(f"NMPCConfig.brake_decel_mps2 must be > 0 or None, "
                             f"got {self.brake_decel_mps2}")


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields, not results
class NMPCResult:
    """One control tick.

    command: what to send; status: IPOPT's return status (or ``invalid_input``,
    ``non_finite_solution``, ``exception: ...``); fallback: None after a good solve,
    ``'shifted'`` (next step of the last good plan) or ``'brake'``; solve_ms: wall time of the
    solver call (0 when it was not called); predicted_states (N+1, 4) ``[x, y, v, phi]`` and
    inputs (N, 2) ``[a, delta]`` of the plan applied (for a fallback: its inputs rolled out
    from the measured state); iterations: IPOPT iterations (-1 when not called); cost: the
    objective of the solution (nan for a fallback).
    """

    command: Command
    status: str
    fallback: str | None
    solve_ms: float
    predicted_states: np.ndarray
    inputs: np.ndarray
    iterations: int = -1
    cost: float = float("nan")

    @property
    def success(self) -> bool:
        return self.fallback is None


# The limits a limits object must have; min_speed_mps and the body geometry (which the NMPC
# does not use) default to ``VehicleLimits()``'s.
_REQUIRED_LIMITS = ("wheelbase_m", "max_speed_mps", "max_steer_rad", "max_accel_mps2",
                    "max_decel_mps2", "max_steer_rate_radps")


def _resolve_limits(limits: Any, overrides: dict[str, float | None]) -> VehicleLimits:
    values: dict[str, float] = {}
    for name in (f.name for f in fields(VehicleLimits)):
        value = overrides.get(name)
        if value is None and limits is not None:
            value = getattr(limits, name, None)
            if value is None and name in _REQUIRED_LIMITS:
                raise AttributeError(f"limits object {type(limits).__name__} has no {name}")
        if value is not None:
            values[name] = float(value)
    resolved = VehicleLimits(**values)
    if not resolved.max_steer_rad < math.pi / 2:
        raise ValueError(f"NMPC limit max_steer_rad must be < pi/2, got {resolved.max_steer_rad}")
    return resolved


class NMPC:
    """Constrained NMPC (CasADi + IPOPT) tracking a reference trajectory.

    ``NMPC(config=NMPCConfig(), limits=None, *, wheelbase_m=None, max_speed_mps=None, ...)``:
    a limit given as keyword wins over the attribute of ``limits`` (any object with
    ``wheelbase_m, max_speed_mps, max_steer_rad, max_accel_mps2, max_decel_mps2,
    max_steer_rate_radps`` and optionally ``min_speed_mps``, e.g. a ``VehicleLimits`` or a
    ``VehicleParams``), which wins over the ``VehicleLimits()`` defaults. ``self.limits`` is
    the resolved ``VehicleLimits``.
    """

    def __init__(self, config: NMPCConfig | None = None, limits: Any = None, *,
                 wheelbase_m: float | None = None, max_speed_mps: float | None = None,
                 min_speed_mps: float | None = None, max_steer_rad: float | None = None,
                 max_accel_mps2: float | None = None, max_decel_mps2: float | None = None,
                 max_steer_rate_radps: float | None = None) -> None:
        self.config = config if config is not None else NMPCConfig()
        self.limits = _resolve_limits(limits, {
            "wheelbase_m": wheelbase_m, "max_speed_mps": max_speed_mps,
            "min_speed_mps": min_speed_mps, "max_steer_rad": max_steer_rad,
            "max_accel_mps2": max_accel_mps2, "max_decel_mps2": max_decel_mps2,
            "max_steer_rate_radps": max_steer_rate_radps})
        self.horizon_steps = int(self.config.horizon_steps)
        self.dt_s = float(self.config.dt_s)
        self._build()
        self.fallback_count = 0
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        cfg, lim, n = self.config, self.limits, self.horizon_steps
        dt, wb = self.dt_s, lim.wheelbase_m
        z = ca.SX.sym("z", N_STATES)
        u = ca.SX.sym("u", N_INPUTS)

        def rhs(zz: ca.SX, uu: ca.SX) -> ca.SX:
            return ca.vertcat(zz[2] * ca.cos(zz[3]), zz[2] * ca.sin(zz[3]), uu[0],
                              zz[2] * ca.tan(uu[1]) / wb)

        k1 = rhs(z, u)
        k2 = rhs(z + 0.5 * dt * k1, u)
        k3 = rhs(z + 0.5 * dt * k2, u)
        k4 = rhs(z + dt * k3, u)
        step = ca.Function("rk4", [z, u], [z + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])

        # Decision variables, stage-interleaved: [z_0, u_0, z_1, u_1, ..., z_{N-1}, u_{N-1}, z_N].
        zs = [ca.SX.sym(f"z{k}", N_STATES) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", N_INPUTS) for k in range(n)]
        w = []
        for k in range(n):
            w += [zs[k], us[k]]
        w.append(zs[n])
        # Parameters: [z0 (4), delta_applied, a_applied, ref (N+1) x [x, y, v, phi] row-major].
        p_z0 = ca.SX.sym("p_z0", N_STATES)
        p_delta = ca.SX.sym("p_delta")
        p_accel = ca.SX.sym("p_accel")
        p_ref = ca.SX.sym("p_ref", N_STATES * (n + 1))

        cost = 0
        g = [zs[0] - p_z0]
        a_prev, d_prev = p_accel, p_delta
        for k in range(n):
            ak, dk = us[k][0], us[k][1]
            cost += (cfg.w_accel_per_mps2_2 * ak ** 2 + cfg.w_steer_per_rad2 * dk ** 2
                     + cfg.w_jerk_per_mps3_2 * ((ak - a_prev) / dt) ** 2
                     + cfg.w_steer_rate_per_radps2 * ((dk - d_prev) / dt) ** 2)
            g += [zs[k + 1] - step(zs[k], us[k]), dk - d_prev]
            a_prev, d_prev = ak, dk
            # State tracking at k+1.
            ref = p_ref[N_STATES * (k + 1):N_STATES * (k + 2)]
            c, s = ca.cos(ref[3]), ca.sin(ref[3])
            ex, ey = zs[k + 1][0] - ref[0], zs[k + 1][1] - ref[1]
            e_lon = c * ex + s * ey
            e_lat = -s * ex + c * ey
            stage = (cfg.w_lateral_per_m2 * e_lat ** 2 + cfg.w_longitudinal_per_m2 * e_lon ** 2
                     + cfg.w_heading_per_rad2 * (zs[k + 1][3] - ref[3]) ** 2
                     + cfg.w_speed_per_mps2 * (zs[k + 1][2] - ref[2]) ** 2)
            cost += (cfg.terminal_factor if k == n - 1 else 1.0) * stage

        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(p_z0, p_delta, p_accel, p_ref),
               "f": cost, "g": ca.vertcat(*g)}
        if cfg.solver == "ipopt":
            opts: dict[str, Any] = {
                "print_time": False, "error_on_fail": False, "record_time": True,
                "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.max_iter": int(cfg.max_iter),
                "ipopt.tol": float(cfg.tol), "ipopt.acceptable_tol": float(cfg.acceptable_tol),
                "ipopt.acceptable_iter": 5,
            }
            if cfg.max_solve_time_s is not None:
                opts.update({"ipopt.max_cpu_time": float(cfg.max_solve_time_s),
                             "ipopt.max_wall_time": float(cfg.max_solve_time_s)})
            if cfg.warm_start_duals:
                opts.update({"ipopt.warm_start_init_point": "yes",
                             "ipopt.warm_start_bound_push": 1e-6,
                             "ipopt.warm_start_mult_bound_push": 1e-6,
                             "ipopt.mu_init": 1e-3})
            opts.update({k if k.startswith("ipopt.") else f"ipopt.{k}": v
                         for k, v in cfg.ipopt_options})
        else:
            # sqpmethod + qrqp (active set), exact Hessian without convexification: faster than
            # IPOPT here (see docs/experiments/) but with no CPU-time bound; in CasADi 3.8 the
            # "regularize" strategy fails on a 10 m step and "eigen-*" breaks stats().
            opts = {
                "print_time": False, "error_on_fail": False, "record_time": True,
                "print_header": False, "print_iteration": False, "print_status": False,
                "qpsol": "qrqp", "convexify_strategy": "none",
                "max_iter": int(cfg.max_iter), "tol_pr": float(cfg.tol),
                "tol_du": float(cfg.tol),
                "qpsol_options": {"print_iter": False, "print_header": False,
                                  "print_info": False, "error_on_fail": False},
            }
        self._solver = ca.nlpsol("nmpc", cfg.solver, nlp, opts)
        self._cost_fn = ca.Function("nmpc_cost", [nlp["x"], nlp["p"]], [cost])
        self._step = step
        self._n_w = N_STATES * (n + 1) + N_INPUTS * n
        self._n_g = N_STATES + (N_STATES + 1) * n

        # Bounds.
        inf = np.inf
        lbw = np.full(self._n_w, -inf)
        ubw = np.full(self._n_w, inf)
        for k in range(n + 1):
            if k >= 1:  # z_0 is pinned by the initial-state equality
                lbw[self._z_index(k) + 2] = lim.min_speed_mps
                ubw[self._z_index(k) + 2] = lim.max_speed_mps
            if k < n:
                iu = self._u_index(k)
                lbw[iu:iu + 2] = [-lim.max_decel_mps2, -lim.max_steer_rad]
                ubw[iu:iu + 2] = [lim.max_accel_mps2, lim.max_steer_rad]
        max_step = lim.max_steer_rate_radps * dt
        lbg = np.zeros(self._n_g)
        ubg = np.zeros(self._n_g)
        for k in range(n):
            ir = N_STATES + (N_STATES + 1) * k + N_STATES
            lbg[ir], ubg[ir] = -max_step, max_step
        self._lbw, self._ubw, self._lbg, self._ubg = lbw, ubw, lbg, ubg

    @staticmethod
    def _z_index(k: int) -> int:
        return (N_STATES + N_INPUTS) * k

    @staticmethod
    def _u_index(k: int) -> int:
        return (N_STATES + N_INPUTS) * k + N_STATES

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.horizon_steps
        stages = w[:-N_STATES].reshape(n, N_STATES + N_INPUTS)
        states = np.vstack([stages[:, :N_STATES], w[-N_STATES:][None, :]])
        return states, stages[:, N_STATES:].copy()

    @staticmethod
    def _pack(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        return np.concatenate([np.hstack([states[:-1], inputs]).ravel(), states[-1]])

    # ------------------------------------------------------------------ episode state
    def reset(self) -> None:
        """Start a new episode: forget the plan, the warm start and the fallback counter."""
        self.fallback_count = 0
        self._plan_inputs: np.ndarray | None = None  # last good plan's inputs (N, 2)
        self._plan_cursor = 0  # next index of the last good plan to apply on a failure
        self._w_guess: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._applied_accel = 0.0

    # ------------------------------------------------------------------ reference
    def reference_on_grid(self, reference: Any, t_now_s: float | None = None,
                          phi_now_rad: float | None = None) -> np.ndarray:
        """The reference sampled at the MPC's steps ``k = 0..N``, shape (N+1, 4).

        ``reference``: an object with ``t_s`` (M,) and ``states`` (M, 4) ``[x, y, v, phi]``
        (e.g. ``observenet.planning.trajectory.Trajectory``, whose times are relative to the
        planning time), sampled at ``t_now_s + k * dt`` (``t_now_s`` defaults to 0: the
        reference was planned now; pass the time since then, or the absolute time for a
        reference with absolute times); or an array (M, 4) whose row ``i`` is the reference
        ``i * dt`` after now (row 0 = now), or a single state (4,). Linear interpolation,
        headings unwrapped; before the first / after the last sample the end values are held.
        With ``phi_now_rad`` the headings are shifted by a multiple of 2 pi to lie within pi of
        it at ``k = 0``. The reference and the state must be in the same frame (for a
        Trajectory in the ego frame of now, the state is ``[0, 0, v, 0]``).
        """
        if hasattr(reference, "t_s") and hasattr(reference, "states"):
            t_ref = np.asarray(reference.t_s, dtype=float).reshape(-1)
            s_ref = np.asarray(reference.states, dtype=float)
        else:
            s_ref = np.asarray(reference, dtype=float)
            if s_ref.ndim == 1:
                s_ref = s_ref[None, :]
            t_ref = np.arange(s_ref.shape[0]) * self.dt_s
        t0 = 0.0 if t_now_s is None else float(t_now_s)
        if s_ref.ndim != 2 or s_ref.shape[1] < N_STATES or s_ref.shape[0] != t_ref.shape[0] \
                or s_ref.shape[0] == 0:
            raise ValueError(f"reference states must be (M, 4) with M = len(t_s) >= 1, "
                             f"got {s_ref.shape} and {t_ref.shape}")
        s_ref = s_ref[:, :N_STATES]
        if not np.all(np.isfinite(t_ref)):  # the caller falls back on a non-finite reference
            return np.full((self.horizon_steps + 1, N_STATES), np.nan)
        t_grid = t0 + self.dt_s * np.arange(self.horizon_steps + 1)
        if s_ref.shape[0] == 1:
            out = np.repeat(s_ref, self.horizon_steps + 1, axis=0)
        else:
            if np.any(np.diff(t_ref) <= 0):
                raise ValueError("reference t_s must be strictly increasing")
            out = np.empty((self.horizon_steps + 1, N_STATES))
            phi = np.unwrap(s_ref[:, 3]) if np.all(np.isfinite(s_ref[:, 3])) else s_ref[:, 3]
            for j, col in enumerate((s_ref[:, 0], s_ref[:, 1], s_ref[:, 2], phi)):
                out[:, j] = np.interp(t_grid, t_ref, col)
        out[:, 3] = np.unwrap(out[:, 3]) if np.all(np.isfinite(out[:, 3])) else out[:, 3]
        if phi_now_rad is not None and math.isfinite(phi_now_rad) and math.isfinite(out[0, 3]):
            out[:, 3] += 2 * math.pi * round((phi_now_rad - out[0, 3]) / (2 * math.pi))
        return out

    # ------------------------------------------------------------------ control
    def command(self, state: EgoState | np.ndarray, reference: Any,
                current_delta_rad: float = 0.0, **kwargs: Any) -> Command:
        """``control(...).command``: the issue's ``control(state, reference) -> Command``."""
        return self.control(state, reference, current_delta_rad, **kwargs).command

    def control(self, state: EgoState | np.ndarray, reference: Any,
                current_delta_rad: float = 0.0, *, t_now_s: float | None = None) -> NMPCResult:
        """Solve one tick. ``state``: EgoState or ``[x, y, v, phi]``; ``reference``: see
        ``reference_on_grid``; ``current_delta_rad``: the steering applied now (the steering
        rate constraint starts from it)."""
        lim = self.limits
        z0 = (state.as_array() if isinstance(state, EgoState)
              else np.asarray(state, dtype=float).reshape(-1)[:N_STATES]).astype(float)
        # A measured speed slightly outside the limits (noise at standstill, overspeed) would
        # make the speed bounds infeasible: the plan starts from the speed clipped into them.
        # The applied steering is clipped likewise.
        z0[2] = min(max(z0[2], lim.min_speed_mps), lim.max_speed_mps) if math.isfinite(z0[2]) \
            else z0[2]
        delta_now = float(current_delta_rad)
        if math.isfinite(delta_now):
            delta_now = min(max(delta_now, -lim.max_steer_rad), lim.max_steer_rad)
        ref = self.reference_on_grid(reference, t_now_s, phi_now_rad=float(z0[3]))
        if not (np.all(np.isfinite(z0)) and np.all(np.isfinite(ref)) and math.isfinite(delta_now)):
            return self._fallback(z0, delta_now, "invalid_input", 0.0, -1)

        params = np.concatenate([z0, [delta_now, self._applied_accel], ref.ravel()])
        w0, lam_x0, lam_g0 = self._initial_guess(z0, delta_now)
        args: dict[str, Any] = {"x0": w0, "p": params, "lbx": self._lbw, "ubx": self._ubw,
                                "lbg": self._lbg, "ubg": self._ubg}
        if lam_x0 is not None and lam_g0 is not None:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        t_start = time.perf_counter()
        try:
            sol = self._solver(**args)
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            iterations = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # error_on_fail is off; this is a CasADi-level error
            solve_ms = (time.perf_counter() - t_start) * 1e3
            return self._fallback(z0, delta_now, f"exception: {exc}", solve_ms, -1)
        solve_ms = (time.perf_counter() - t_start) * 1e3
        w = np.asarray(sol["x"]).reshape(-1)
        if status not in SUCCESS_STATUSES:
            return self._fallback(z0, delta_now, status, solve_ms, iterations)
        if not np.all(np.isfinite(w)):
            return self._fallback(z0, delta_now, "non_finite_solution", solve_ms, iterations)

        states, inputs = self._unpack(w)
        inputs = self._clip_inputs(inputs, delta_now)
        self._plan_inputs = inputs
        self._plan_cursor = 1
        self._store_warm_start(states, inputs,
                               np.asarray(sol["lam_x"]).reshape(-1),
                               np.asarray(sol["lam_g"]).reshape(-1))
        return self._apply(z0[2], states, inputs, status=status, fallback=None, solve_ms=solve_ms,
                           iterations=iterations, cost=float(sol["f"]))

    def objective(self, state: EgoState | np.ndarray, reference: Any, inputs: np.ndarray,
                  current_delta_rad: float = 0.0, applied_accel_mps2: float = 0.0,
                  *, t_now_s: float | None = None) -> float:
        """The NMPC's objective for an input sequence (N, 2) ``[a, delta]`` rolled out from
        ``state`` with the model (no clipping, no constraint check): to compare plans."""
        z0 = (state.as_array() if isinstance(state, EgoState)
              else np.asarray(state, dtype=float).reshape(-1)[:N_STATES]).astype(float)
        inputs = np.asarray(inputs, dtype=float).reshape(self.horizon_steps, N_INPUTS)
        ref = self.reference_on_grid(reference, t_now_s, phi_now_rad=float(z0[3]))
        states = np.empty((self.horizon_steps + 1, N_STATES))
        states[0] = z0
        for k in range(self.horizon_steps):
            states[k + 1] = ackermann_step(states[k], inputs[k, 0], inputs[k, 1], self.dt_s,
                                           self.limits.wheelbase_m)
        params = np.concatenate([z0, [current_delta_rad, applied_accel_mps2], ref.ravel()])
        return float(self._cost_fn(self._pack(states, inputs), params))

    # ------------------------------------------------------------------ helpers
    def _make_command(self, v0: float, a: float, delta: float) -> Command:
        lim = self.limits
        v_cmd = min(max(v0 + a * self.dt_s, lim.min_speed_mps), lim.max_speed_mps)
        delta = min(max(delta, -lim.max_steer_rad), lim.max_steer_rad)
        return Command(v_mps=float(v_cmd), delta_rad=float(delta))

    def _clip_inputs(self, inputs: np.ndarray, delta_now: float) -> np.ndarray:
        """Clip a plan's inputs exactly into the bounds (IPOPT satisfies them up to its
        tolerance), the steering rate limit included, from the applied steering on."""
        lim = self.limits
        out = inputs.copy()
        out[:, 0] = np.clip(out[:, 0], -lim.max_decel_mps2, lim.max_accel_mps2)
        max_step = lim.max_steer_rate_radps * self.dt_s
        prev = delta_now
        for k in range(out.shape[0]):
            d = min(max(out[k, 1], prev - max_step), prev + max_step)
            out[k, 1] = min(max(d, -lim.max_steer_rad), lim.max_steer_rad)
            prev = out[k, 1]
        return out

    def _rollout(self, z0: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Roll ``inputs`` out from ``z0``; an acceleration that would leave the speed bounds
        is cut so the speed stays inside them. Returns (states (N+1, 4), inputs used)."""
        lim = self.limits
        states = np.empty((inputs.shape[0] + 1, N_STATES))
        used = inputs.copy()
        states[0] = z0
        for k in range(inputs.shape[0]):
            v = states[k, 2]
            used[k, 0] = min(max(used[k, 0], (lim.min_speed_mps - v) / self.dt_s),
                             (lim.max_speed_mps - v) / self.dt_s)
            states[k + 1] = ackermann_step(states[k], used[k, 0], used[k, 1], self.dt_s, lim.wheelbase_m)
        return states, used

    def _brake_inputs(self, count: int, delta: float) -> np.ndarray:
        decel = self.config.brake_decel_mps2
        decel = self.limits.max_decel_mps2 if decel is None else min(decel,
                                                                      self.limits.max_decel_mps2)
        return np.tile([-decel, delta], (count, 1)).astype(float)

    def _fallback(self, z0: np.ndarray, delta_now: float, status: str, solve_ms: float,
                  iterations: int) -> NMPCResult:
        """Apply the next step of the last good plan, or brake holding the steering."""
        n = self.horizon_steps
        self.fallback_count += 1
        # A non-finite measurement is replaced by the last plan's prediction of now (or 0).
        predicted = self._w_guess[:N_STATES] if self._w_guess is not None else np.zeros(N_STATES)
        z_safe = np.where(np.isfinite(z0), z0, predicted)
        d_hold = delta_now if math.isfinite(delta_now) else 0.0
        if self._plan_inputs is not None and self._plan_cursor < n:
            kind = "shifted"
            rest = self._plan_inputs[self._plan_cursor:]
            self._plan_cursor += 1
            inputs = np.vstack([rest, self._brake_inputs(n - rest.shape[0], float(rest[-1, 1]))])
        else:
            kind = "brake"
            self._plan_inputs = None
            inputs = self._brake_inputs(n, d_hold)
        inputs = self._clip_inputs(inputs, d_hold)
        states, inputs = self._rollout(z_safe, inputs)
        # Warm start from the fallback plan; the multipliers of the failed solve are not used.
        self._store_warm_start(states, inputs, None, None)
        return self._apply(z_safe[2], states, inputs, status=status, fallback=kind, solve_ms=solve_ms,
                           iterations=iterations)

    def _apply(self, v_mps: float, states: np.ndarray, inputs: np.ndarray, **result: Any) -> NMPCResult:
        """The plan's first input as the command (remembered as the applied acceleration), and
        the result around it; ``result``: NMPCResult's other fields."""
        a0, d0 = float(inputs[0, 0]), float(inputs[0, 1])
        self._applied_accel = a0
        return NMPCResult(command=self._make_command(v_mps, a0, d0), predicted_states=_frozen(states),
                          inputs=_frozen(inputs), **result)

    def _store_warm_start(self, states: np.ndarray, inputs: np.ndarray,
                          lam_x: np.ndarray | None, lam_g: np.ndarray | None) -> None:
        """Keep the plan shifted by one step as the next initial guess."""
        z_last = ackermann_step(states[-1], inputs[-1, 0], inputs[-1, 1], self.dt_s, self.limits.wheelbase_m)
        z_last[2] = min(max(z_last[2], self.limits.min_speed_mps), self.limits.max_speed_mps)
        s_shift = np.vstack([states[1:], z_last[None, :]])
        u_shift = np.vstack([inputs[1:], inputs[-1:]])
        self._w_guess = self._pack(s_shift, u_shift)
        if lam_x is None or lam_g is None:
            self._lam_x = self._lam_g = None
            return
        block_w = N_STATES + N_INPUTS
        self._lam_x = np.concatenate([lam_x[block_w:], lam_x[-block_w:]])
        block_g = N_STATES + 1
        dyn = lam_g[N_STATES:]
        self._lam_g = np.concatenate([dyn[:N_STATES], dyn[block_g:], dyn[-block_g:]])

    def _initial_guess(self, z0: np.ndarray, delta_now: float
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        if self._w_guess is None:
            # Cold start: hold speed and the applied steering, rolled out from the state.
            inputs = np.tile([0.0, delta_now], (self.horizon_steps, 1))
            states, inputs = self._rollout(z0, inputs)
            return self._pack(states, inputs), None, None
        w0 = self._w_guess.copy()
        w0[:N_STATES] = z0
        w0 = np.clip(w0, self._lbw, self._ubw)
        if not self.config.warm_start_duals:
            return w0, None, None
        return w0, self._lam_x, self._lam_g


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float, copy=True)
    out.setflags(write=False)
    return out
