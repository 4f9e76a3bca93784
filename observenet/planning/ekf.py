"""Extended Kalman filter (and Rauch-Tung-Striebel smoother) over the predicted ego states.

The network predicts the most likely future states ``ẑ^{<t+1 .. t+K>}``; they are noisy and
need not obey the vehicle model. The filter treats them as measurements of the Ackermann model
(eq. 2, integrated with ``dynamics.ackermann_step``), anchored at the measured current state.

Internal state ``[x, y, v, phi, delta]``: eq. 2 needs the steering to propagate the heading,
and the network does not predict it, so the filter estimates it as a slowly varying latent
(random walk with the steering-rate noise); the speed is a random walk with the acceleration
noise. The returned states are the first four components.

All K measurements are known at once, so by default the forward EKF pass is followed by an RTS
backward pass (``rts_smoother``): every smoothed state uses the whole predicted sequence, which
removes the lag a causal filter has on a curve. The ``no_kalman`` ablation bypasses the module
(``enabled = False`` returns the measurements unchanged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..dynamics import VehicleLimits, ackermann_step


@dataclass(frozen=True)
class EKFConfig:
    """Noise model (1-sigma, SI units).

    Measurement noise: what the network's predicted states scatter by around a smooth motion
    (sub-metre positions at 0.8 m grid cells, ~0.5 m/s speeds, ~3 deg headings).
    Process noise: driving inputs the model does not know, a comfortable 1.5 m/s^2 of
    acceleration and 0.15 rad/s of steering rate (a fifth of the steering-rate limit), plus a
    little position / heading noise for model mismatch (the simulated car yaws less than eq. 2
    predicts; see docs/experiments/).
    Initial state: the measured odometry (tight), the steering loosely (it is not measured).
    """

    enabled: bool = True
    rts_smoother: bool = True
    meas_std_xy_m: float = 0.5
    meas_std_v_mps: float = 0.5
    meas_std_phi_rad: float = 0.05
    accel_std_mps2: float = 1.5
    steer_rate_std_radps: float = 0.15
    pos_std_mps: float = 0.1  # position random walk per second of prediction
    phi_std_radps: float = 0.01
    init_std_xy_m: float = 0.1
    init_std_v_mps: float = 0.1
    init_std_phi_rad: float = 0.01
    init_std_delta_rad: float = 0.1
    substeps: int = 2  # RK4 substeps per frame (0.5 s frames: 0.25 s steps)

    def __post_init__(self) -> None:
        for name in ("meas_std_xy_m", "meas_std_v_mps", "meas_std_phi_rad", "accel_std_mps2",
                     "steer_rate_std_radps", "pos_std_mps", "phi_std_radps", "init_std_xy_m",
                     "init_std_v_mps", "init_std_phi_rad", "init_std_delta_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EKFConfig.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"EKFConfig.substeps must be an integer >= 1, got {self.substeps!r}")


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class AckermannEKF:
    """EKF / RTS smoother on eq. 2 with the steering as a latent state."""

    _FD_EPS = 1e-6

    def __init__(self, config: EKFConfig | None = None, limits: VehicleLimits | None = None):
        self.config = config or EKFConfig()
        self.limits = limits or VehicleLimits()

    def _propagate(self, x: np.ndarray, dt_s: float) -> np.ndarray:
        """x (..., 5) -> (..., 5): eq. 2 with zero acceleration and the state's steering."""
        h = dt_s / self.config.substeps
        delta = np.clip(x[..., 4], -self.limits.max_steer_rad, self.limits.max_steer_rad)
        z = x[..., :4]
        for _ in range(self.config.substeps):
            z = ackermann_step(z, 0.0, delta, h, self.limits.wheelbase_m)
        return np.concatenate([z, x[..., 4:5]], axis=-1)

    def _predict(self, x: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Propagated state and its Jacobian (forward differences, one batched model call)."""
        batch = np.concatenate([x[None], x[None] + self._FD_EPS * np.eye(5)])
        out = self._propagate(batch, dt_s)
        jac = (out[1:] - out[0]).T / self._FD_EPS  # column j = d f / d x_j
        return out[0], jac

    def _process_noise(self, dt_s: float) -> np.ndarray:
        c = self.config
        return np.diag([(c.pos_std_mps * dt_s) ** 2, (c.pos_std_mps * dt_s) ** 2,
                        (c.accel_std_mps2 * dt_s) ** 2, (c.phi_std_radps * dt_s) ** 2,
                        (c.steer_rate_std_radps * dt_s) ** 2])

    def smooth(self, states: np.ndarray, dt_s: float, initial_state, initial_delta_rad: float = 0.0) -> np.ndarray:
        """Smooth K predicted states.

        states: (K, 4) ẑ^{<t+k>} = [x, y, v, phi] at ``k * dt_s``, k = 1..K (NaN rows skip the
          update); initial_state: (4,) the measured state at t in the same frame;
          initial_delta_rad: the current steering if known. Returns (K, 4); headings follow the
          measurements' branch (unwrapped relative to the initial heading).
        """
        meas = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        if not self.config.enabled or len(meas) == 0:
            return meas.copy()
        c = self.config
        x0 = np.asarray(initial_state, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_state must be finite, got {initial_state!r}")
        dt = float(dt_s)
        x = np.r_[x0, float(np.clip(initial_delta_rad, -self.limits.max_steer_rad, self.limits.max_steer_rad))]
        p = np.diag([c.init_std_xy_m ** 2, c.init_std_xy_m ** 2, c.init_std_v_mps ** 2,
                     c.init_std_phi_rad ** 2, c.init_std_delta_rad ** 2])
        r = np.diag([c.meas_std_xy_m ** 2, c.meas_std_xy_m ** 2, c.meas_std_v_mps ** 2, c.meas_std_phi_rad ** 2])
        q = self._process_noise(dt)
        n = len(meas)
        xf, pf, xp, pp, jac = (np.empty((n, 5)), np.empty((n, 5, 5)), np.empty((n, 5)),
                               np.empty((n, 5, 5)), np.empty((n, 5, 5)))
        for k in range(n):
            x_pred, f = self._predict(x, dt)
            p_pred = f @ p @ f.T + q
            xp[k], pp[k], jac[k] = x_pred, p_pred, f
            z = meas[k]
            if np.all(np.isfinite(z)):
                innov = z - x_pred[:4]
                innov[3] = _wrap(innov[3])
                s = p_pred[:4, :4] + r
                gain = np.linalg.solve(s, p_pred[:4, :]).T  # P H^T S^-1, H = [I 0]
                x = x_pred + gain @ innov
                p = p_pred - gain @ p_pred[:4, :]
            else:
                x, p = x_pred, p_pred
            p = 0.5 * (p + p.T)
            xf[k], pf[k] = x, p
        out = xf.copy()
        if c.rts_smoother:
            for k in range(n - 2, -1, -1):
                gain = np.linalg.solve(pp[k + 1], jac[k + 1] @ pf[k]).T  # P_f F^T P_p^-1
                diff = out[k + 1] - xp[k + 1]
                diff[3] = _wrap(diff[3])
                out[k] = xf[k] + gain @ diff
        return out[:, :4]


def smooth(states: np.ndarray, dt_s: float, initial_state, *, initial_delta_rad: float = 0.0,
           config: EKFConfig | None = None, limits: VehicleLimits | None = None) -> np.ndarray:
    """``AckermannEKF(config, limits).smooth(...)``: (K, 4) smoothed states."""
    return AckermannEKF(config, limits).smooth(states, dt_s, initial_state, initial_delta_rad)
