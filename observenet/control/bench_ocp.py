"""Our NMPC against python-control's ``control.optimal.solve_ocp`` on the same problem.

The problem is one NMPC tick: a car 1 m off a R = 30 m circle driven at 8 m/s, 0.1 rad heading
error, 7 m/s; same model (RK4 Ackermann, dt 0.1 s), horizon (20 steps), weights and bounds.
python-control has no notion of the previous input or of the time index in its cost
``L(x, u)``, so its system state is augmented with the last input and the step index:
``x_aug = [x, y, v, phi, a_prev, delta_prev, k]`` (update: RK4, ``u``, ``k + 1``); then its
summed discrete cost ``sum_{i<N} L(x_i, u_i) + V(x_N)`` equals ours term by term, and the steering
rate bound is a ``NonlinearConstraint`` on ``u[1] - x_aug[5]``. Its solver is scipy's SLSQP
over the 2 x 21 inputs (single shooting, finite-difference gradients), so a solve takes seconds:
``n_solves`` stays small. Both objectives are evaluated with ``NMPC.objective``.

``python -m observenet.control.bench_ocp`` prints the dict.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np

from ..dynamics import ackermann_step
from .nmpc import NMPC, NMPCConfig


def circle_reference(n_steps: int, dt_s: float, radius_m: float = 30.0,
                     speed_mps: float = 8.0, t0_s: float = 0.0) -> np.ndarray:
    """(n_steps + 1, 4) reference from ``t0_s`` on a counter-clockwise circle centred at
    (0, radius), starting at the origin heading +x at t = 0."""
    t = t0_s + dt_s * np.arange(n_steps + 1)
    th = speed_mps * t / radius_m
    return np.stack([radius_m * np.sin(th), radius_m * (1 - np.cos(th)),
                     np.full_like(t, speed_mps), th], axis=1)


def python_control_ratio(n_solves: int = 3, config: NMPCConfig | None = None) -> dict[str, Any]:
    """Median solve time of our NMPC (cold: after ``reset``, ``n_solves`` repetitions) and of
    python-control's ``solve_ocp`` on the same problem; ``ratio`` = theirs / ours (cold).
    ``ours_warm_ms``: our next tick (state = the plan's step 1, reference one step on),
    warm-started from the shifted plan, as in closed loop. The objectives of both solutions
    (``NMPC.objective``) and their largest input difference show it is the same problem."""
    import control as ct
    from scipy.optimize import NonlinearConstraint, OptimizeWarning

    if n_solves < 1:
        raise ValueError(f"n_solves must be >= 1, got {n_solves}")
    nmpc = NMPC(config)
    cfg, lim, n, dt = nmpc.config, nmpc.limits, nmpc.horizon_steps, nmpc.dt_s
    z0 = np.array([0.0, 1.0, 7.0, 0.1])
    delta_prev, accel_prev = 0.0, 0.0
    ref = nmpc.reference_on_grid(circle_reference(n, dt), phi_now_rad=float(z0[3]))

    # Ours.
    ours_ms, warm_ms = [], []
    result = None
    for _ in range(n_solves):
        nmpc.reset()
        result = nmpc.control(z0, ref, delta_prev)
        ours_ms.append(result.solve_ms)
        warm = nmpc.control(result.predicted_states[1], circle_reference(n, dt, t0_s=dt),
                            result.command.delta_rad)
        warm_ms.append(warm.solve_ms)
        nmpc.reset()
    assert result is not None

    # python-control, same problem.
    def update(t: float, x: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
        z_next = ackermann_step(x[:4], u[0], u[1], dt, lim.wheelbase_m)
        return np.concatenate([z_next, u, [x[6] + 1.0]])

    sys = ct.nlsys(update, None, inputs=2, outputs=7, states=7, dt=dt, name="ackermann_aug")

    def state_cost(x: np.ndarray, k: int) -> float:
        r = ref[k]
        ex, ey = x[0] - r[0], x[1] - r[1]
        c, s = math.cos(r[3]), math.sin(r[3])
        e_lon, e_lat = c * ex + s * ey, -s * ex + c * ey
        return (cfg.w_lateral_per_m2 * e_lat ** 2 + cfg.w_longitudinal_per_m2 * e_lon ** 2
                + cfg.w_heading_per_rad2 * (x[3] - r[3]) ** 2
                + cfg.w_speed_per_mps2 * (x[2] - r[2]) ** 2)

    def integral_cost(x: np.ndarray, u: np.ndarray) -> float:
        k = int(x[6] + 0.5)  # the step index, carried in the state
        cost = (cfg.w_accel_per_mps2_2 * u[0] ** 2 + cfg.w_steer_per_rad2 * u[1] ** 2
                + cfg.w_jerk_per_mps3_2 * ((u[0] - x[4]) / dt) ** 2
                + cfg.w_steer_rate_per_radps2 * ((u[1] - x[5]) / dt) ** 2)
        if k >= 1:
            cost += state_cost(x, k)
        return cost

    def terminal_cost(x: np.ndarray, u: np.ndarray) -> float:
        return cfg.terminal_factor * state_cost(x, n)

    inf = np.inf
    constraints = [
        ct.optimal.input_range_constraint(sys, [-lim.max_decel_mps2, -lim.max_steer_rad],
                                          [lim.max_accel_mps2, lim.max_steer_rad]),
        ct.optimal.state_range_constraint(sys, [-inf, -inf, lim.min_speed_mps, -inf] + [-inf] * 3,
                                          [inf, inf, lim.max_speed_mps, inf] + [inf] * 3),
        (NonlinearConstraint, lambda x, u: u[1] - x[5],
         -lim.max_steer_rate_radps * dt, lim.max_steer_rate_radps * dt),
    ]
    timepts = dt * np.arange(n + 1)
    x_aug0 = np.concatenate([z0, [accel_prev, delta_prev, 0.0]])
    theirs_ms, theirs = [], None
    for _ in range(n_solves):
        t0 = time.perf_counter()
        with warnings.catch_warnings():  # scipy: the infinite state bounds are dropped
            warnings.simplefilter("ignore", OptimizeWarning)
            theirs = ct.optimal.solve_ocp(sys, timepts, x_aug0, integral_cost,
                                          trajectory_constraints=constraints,
                                          terminal_cost=terminal_cost, print_summary=False)
        theirs_ms.append((time.perf_counter() - t0) * 1e3)
    assert theirs is not None
    u_theirs = np.asarray(theirs.inputs).T[:n]
    ours_med, theirs_med = float(np.median(ours_ms)), float(np.median(theirs_ms))
    return {
        "ours_ms": ours_med,
        "ours_warm_ms": float(np.median(warm_ms)),
        "python_control_ms": theirs_med,
        "ratio": theirs_med / ours_med,
        "ours_status": result.status,
        "python_control_success": bool(theirs.success),
        "ours_objective": nmpc.objective(z0, ref, result.inputs, delta_prev, accel_prev),
        "python_control_objective": nmpc.objective(z0, ref, u_theirs, delta_prev, accel_prev),
        "max_input_difference": float(np.max(np.abs(u_theirs - result.inputs))),
        "n_solves": n_solves,
    }


if __name__ == "__main__":
    print(python_control_ratio())
