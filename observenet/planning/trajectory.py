"""A timed state trajectory ``z^{<t+i>} = [x, y, v, phi]`` (eq. 1) in a stated frame.

Planners return trajectories in the ego frame at the planning time (the grid's frame); the NMPC
takes its reference in the world frame (``to_world(pose)``, pose = the ego's world pose at the
planning time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a copy: the trajectory owns its arrays
    a.setflags(write=False)
    return a


def _pose(pose) -> tuple[float, float, float]:
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"a pose must be three finite numbers (x_m, y_m, phi_rad), got {pose!r}")
    return float(p[0]), float(p[1]), float(p[2])


@dataclass(frozen=True)
class Trajectory:
    """States at times relative to now.

    t_s: (N,) seconds relative to the planning time, strictly increasing, N >= 1.
    states: (N, 4) ``[x_m, y_m, v_mps, phi_rad]`` of the rear-axle centre in ``frame``;
      phi is continuous along the trajectory (not wrapped).
    delta_rad: optional (N,) steering angle at each time.
    frame: what the coordinates are relative to: ``"ego"`` (the ego frame at the planning time,
      +x forward, +y left, origin at the rear axle) or ``"world"``.
    """

    t_s: np.ndarray
    states: np.ndarray
    delta_rad: np.ndarray | None = None
    frame: str = "ego"

    def __post_init__(self) -> None:
        t = _frozen(self.t_s).reshape(-1)
        z = _frozen(self.states)
        if z.ndim != 2 or z.shape != (len(t), 4) or len(t) < 1:
            raise ValueError(f"Trajectory: t_s (N,) and states (N, 4) with N >= 1, got {t.shape} "
                             f"and {z.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("Trajectory.t_s must be strictly increasing")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "states", z)
        if self.delta_rad is not None:
            d = _frozen(self.delta_rad).reshape(-1)
            if d.shape != t.shape:
                raise ValueError(f"Trajectory.delta_rad must have shape {t.shape}, got {d.shape}")
            object.__setattr__(self, "delta_rad", d)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def xy(self) -> np.ndarray:
        """(N, 2) positions."""
        return self.states[:, :2]

    @property
    def v_mps(self) -> np.ndarray:
        return self.states[:, 2]

    @property
    def phi_rad(self) -> np.ndarray:
        return self.states[:, 3]

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def _with(self, states: np.ndarray, frame: str) -> Trajectory:
        return Trajectory(self.t_s, states, self.delta_rad, frame)

    def to_world(self, pose) -> Trajectory:
        """This trajectory, given in the ego frame of the world pose ``pose = (x, y, phi)``,
        re-expressed in the world frame."""
        if self.frame == "world":
            raise ValueError("Trajectory.to_world: the trajectory is already in the world frame")
        x0, y0, phi0 = _pose(pose)
        c, s = math.cos(phi0), math.sin(phi0)
        z = self.states.copy()
        z[:, 0] = x0 + c * self.states[:, 0] - s * self.states[:, 1]
        z[:, 1] = y0 + s * self.states[:, 0] + c * self.states[:, 1]
        z[:, 3] = self.states[:, 3] + phi0
        return self._with(z, "world")

    def to_frame(self, pose, frame: str = "ego") -> Trajectory:
        """This world-frame trajectory in the ego frame of the world pose ``pose`` (labelled
        ``frame``)."""
        if self.frame != "world":
            raise ValueError(f"Trajectory.to_frame needs a world-frame trajectory, this one is "
                             f"in {self.frame!r}")
        x0, y0, phi0 = _pose(pose)
        c, s = math.cos(phi0), math.sin(phi0)
        dx, dy = self.states[:, 0] - x0, self.states[:, 1] - y0
        z = self.states.copy()
        z[:, 0] = c * dx + s * dy
        z[:, 1] = -s * dx + c * dy
        z[:, 3] = self.states[:, 3] - phi0
        return self._with(z, frame)

    def sample(self, t_s) -> Trajectory:
        """Linear interpolation at the times ``t_s`` (M,) (increasing); headings are unwrapped
        first, so a trajectory through phi = +-pi interpolates the short way. Outside
        ``[t_s[0], t_s[-1]]`` the end states are held (no extrapolation)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        z = self.states
        # np.unwrap changes nothing (bit for bit) when no step exceeds pi, the usual case; the
        # check is ~4x cheaper than the unwrap on a planner's 31 states.
        if len(z) > 1 and not np.abs(z[1:, 3] - z[:-1, 3]).max() < np.pi:
            z = z.copy()
            z[:, 3] = np.unwrap(z[:, 3])
        if len(self.t_s) == 1:
            out = np.repeat(z, len(t), axis=0)
            delta = None if self.delta_rad is None else np.repeat(self.delta_rad, len(t))
        else:
            out = np.empty((len(t), 4))
            for j in range(4):
                out[:, j] = np.interp(t, self.t_s, z[:, j])
            delta = None if self.delta_rad is None else np.interp(t, self.t_s, self.delta_rad)
        return Trajectory(t, out, delta, self.frame)

    def shifted(self, dt_s: float) -> Trajectory:
        """The same states with times ``t_s + dt_s``."""
        return Trajectory(self.t_s + float(dt_s), self.states, self.delta_rad, self.frame)
