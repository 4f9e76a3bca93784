"""Named state shared by the world, the drivers and the closed loop (SI units, rad)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EgoState:
    """Kinematic state of a vehicle's rear-axle centre, the reference point of eq. 2.

    x_m, y_m: world position; v_mps: signed forward speed; phi_rad: yaw, counter-clockwise
    from +x; yaw_rate_radps: measured yaw rate (not part of the model state ``[x, y, v, phi]``).
    """

    x_m: float
    y_m: float
    v_mps: float
    phi_rad: float
    yaw_rate_radps: float = 0.0

    def as_array(self) -> np.ndarray:
        """``[x, y, v, phi]``, shape (4,)."""
        return np.array([self.x_m, self.y_m, self.v_mps, self.phi_rad])


@dataclass(frozen=True)
class Command:
    """A control command: target forward speed and front-wheel (bicycle) steering angle."""

    v_mps: float
    delta_rad: float
