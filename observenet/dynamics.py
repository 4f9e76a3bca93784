"""The kinematic Ackermann (bicycle) model of eq. 2, in numpy, vectorised over leading dims.

State ``z = [x, y, v, phi]`` of the rear-axle centre (the reference point of
``sim_pybullet.state.EgoState``): position (m), signed forward speed (m/s), yaw (rad,
counter-clockwise from +x). Inputs: longitudinal acceleration ``a`` (m/s^2) and front-wheel
(bicycle) steering angle ``delta`` (rad)::

    x'   = v cos(phi)
    y'   = v sin(phi)
    v'   = a
    phi' = v tan(delta) / L

Eq. 2 of the paper is the explicit Euler step of this model. ``ackermann_step`` integrates it with
RK4 (inputs held over the step), which the NMPC uses as its reference model in tests and the EKF
uses as its process model. ``arc_rollout`` integrates it exactly for piecewise-constant curvature
given the distance travelled per step (the rear axle moves on circular arcs whatever the speed
profile), with no Python loop over time: the DWA rolls out hundreds of candidates with it.

``VehicleLimits`` (L and the command limits) is ``sim_pybullet.state.VehicleLimits``, re-exported.
"""

from __future__ import annotations

import numpy as np

from sim_pybullet.state import VehicleLimits  # noqa: F401  (re-exported)


def ackermann_derivative(states: np.ndarray, accel, delta, wheelbase_m: float) -> np.ndarray:
    """dz/dt of eq. 2. states (..., 4) [x, y, v, phi]; accel, delta broadcast to (...)."""
    z = np.asarray(states, dtype=np.float64)
    v, phi = z[..., 2], z[..., 3]
    a = np.broadcast_to(np.asarray(accel, dtype=np.float64), v.shape)
    kappa = np.tan(np.asarray(delta, dtype=np.float64)) / wheelbase_m
    return np.stack(np.broadcast_arrays(v * np.cos(phi), v * np.sin(phi), a, v * kappa), axis=-1)


def ackermann_step(states: np.ndarray, accel, delta, dt_s: float, wheelbase_m: float) -> np.ndarray:
    """One RK4 step of eq. 2 with ``accel`` and ``delta`` held over ``dt_s``.

    states (..., 4) [x, y, v, phi]; accel (m/s^2), delta (rad) broadcast to (...); returns (..., 4).
    The speed is not clipped: a braking input that would cross v = 0 within the step drives the
    model backwards, as eq. 2 does (callers that brake to a stop give the matching ``accel``).
    """
    z = np.asarray(states, dtype=np.float64)
    h = float(dt_s)
    k1 = ackermann_derivative(z, accel, delta, wheelbase_m)
    k2 = ackermann_derivative(z + 0.5 * h * k1, accel, delta, wheelbase_m)
    k3 = ackermann_derivative(z + 0.5 * h * k2, accel, delta, wheelbase_m)
    k4 = ackermann_derivative(z + h * k3, accel, delta, wheelbase_m)
    return z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(state0: np.ndarray, accel: np.ndarray, delta: np.ndarray, dt_s: float,
            wheelbase_m: float, substeps: int = 1) -> np.ndarray:
    """Integrate eq. 2 over T steps of ``dt_s`` (RK4, ``substeps`` per step).

    state0 (..., 4); accel, delta (..., T) piecewise constant per step (broadcast against each
    other and state0's batch dims). Returns (..., T + 1, 4), the start state first.
    """
    z = np.asarray(state0, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    d = np.asarray(delta, dtype=np.float64)
    a, d = np.broadcast_arrays(a, d)
    batch = np.broadcast_shapes(z.shape[:-1], a.shape[:-1])
    n_steps = a.shape[-1]
    z = np.broadcast_to(z, batch + (4,)).copy()
    out = np.empty(batch + (n_steps + 1, 4))
    out[..., 0, :] = z
    h = float(dt_s) / int(substeps)
    for k in range(n_steps):  # the loop runs over time; every sample advances together
        for _ in range(int(substeps)):
            z = ackermann_step(z, a[..., k], d[..., k], h, wheelbase_m)
        out[..., k + 1, :] = z
    return out


def arc_rollout(state0: np.ndarray, ds_m: np.ndarray, curvature_1pm: np.ndarray,
                speeds_mps: np.ndarray) -> np.ndarray:
    """Exact integration of eq. 2's geometry for piecewise-constant curvature.

    Over step k the rear axle travels the distance ``ds_m[..., k]`` (>= 0) on a circular arc of
    curvature ``curvature_1pm[..., k]`` (= tan(delta) / L); position and heading along an arc
    depend only on the distance travelled, not on how the speed varied, so this is exact for any
    speed profile. state0 (..., 4); ds_m, curvature_1pm (..., T); speeds_mps (..., T + 1) are
    copied into the speed column (the caller computes them with the same speed profile as ds).
    Returns (..., T + 1, 4). No Python loop: cumulative sums along the time axis.
    """
    z0 = np.asarray(state0, dtype=np.float64)
    ds = np.asarray(ds_m, dtype=np.float64)
    kappa = np.asarray(curvature_1pm, dtype=np.float64)
    ds, kappa = np.broadcast_arrays(ds, kappa)
    batch = np.broadcast_shapes(z0.shape[:-1], ds.shape[:-1])
    ds = np.broadcast_to(ds, batch + ds.shape[-1:])
    kappa = np.broadcast_to(kappa, batch + kappa.shape[-1:])
    z0 = np.broadcast_to(z0, batch + (4,))
    dphi = ds * kappa
    phi = z0[..., 3:4] + np.concatenate([np.zeros(batch + (1,)), np.cumsum(dphi, axis=-1)], axis=-1)
    # Chord of an arc: length ds * sinc(dphi / 2), direction phi_start + dphi / 2.
    half = 0.5 * dphi
    chord = ds * np.sinc(half / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
    mid = phi[..., :-1] + half
    zeros = np.zeros(batch + (1,))
    x = z0[..., 0:1] + np.concatenate([zeros, np.cumsum(chord * np.cos(mid), axis=-1)], axis=-1)
    y = z0[..., 1:2] + np.concatenate([zeros, np.cumsum(chord * np.sin(mid), axis=-1)], axis=-1)
    v = np.broadcast_to(np.asarray(speeds_mps, dtype=np.float64), x.shape)
    return np.stack([x, y, v, phi], axis=-1)


def ramp(x0, target, t_s, rate_up, rate_down):
    """Closed-form rate-limited ramp from ``x0`` to ``target``, then held.

    x0, target broadcast to (...); t_s (T,) times >= 0; rate_up / rate_down (> 0) the largest
    rise / fall rates. Returns (value (..., T), integral (..., T)), the integral of the value
    from 0 to each time (for a speed: the distance travelled).
    """
    x0 = np.asarray(x0, dtype=np.float64)[..., None]
    target = np.asarray(target, dtype=np.float64)[..., None]
    t = np.asarray(t_s, dtype=np.float64)
    dx = target - x0
    rate = np.where(dx >= 0, float(rate_up), float(rate_down))
    t_ramp = np.abs(dx) / rate
    sign = np.sign(dx)
    tr = np.minimum(t, t_ramp)
    value = x0 + sign * rate * tr
    integral = x0 * t + sign * (rate * tr ** 2 / 2 + rate * t_ramp * (t - tr))
    return value, integral
