"""Named state shared by the world, the drivers and the closed loop (SI units, rad)."""

from __future__ import annotations

from dataclasses import dataclass, fields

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


@dataclass(frozen=True, kw_only=True)
class VehicleLimits:
    """Kinematic-model parameters and command limits of a car: the one definition shared by
    the simulator (``sim_pybullet.vehicle.VehicleParams`` is a ``VehicleLimits``) and the
    method's model, planners and controller (``observenet.dynamics`` re-exports it).

    wheelbase_m: L of eq. 2. Speeds: ``min_speed_mps <= v <= max_speed_mps``.
    ``|delta| <= max_steer_rad``, ``|delta'| <= max_steer_rate_radps``,
    ``-max_decel_mps2 <= a <= max_accel_mps2``. length_m, width_m, centre_offset_m: the body box
    and how far its centre lies ahead of the rear axle (for collision footprints).

    The geometry defaults are those of the default ``VehicleParams`` (racecar.urdf at scale 8);
    tests/test_vehicle.py checks that they agree.
    """

    wheelbase_m: float = 2.6
    max_speed_mps: float = 20.0
    max_steer_rad: float = 0.5
    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 6.0
    max_steer_rate_radps: float = 0.7
    min_speed_mps: float = 0.0  # no reverse driving in these scenarios
    length_m: float = 4.5
    width_m: float = 2.32
    centre_offset_m: float = 1.3

    def __post_init__(self) -> None:
        for name in ("wheelbase_m", "max_speed_mps", "max_steer_rad", "max_accel_mps2",
                     "max_decel_mps2", "max_steer_rate_radps", "length_m", "width_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{type(self).__name__}.{name} must be a finite number > 0, got {value!r}")
        if not (np.isfinite(self.min_speed_mps) and 0 <= self.min_speed_mps < self.max_speed_mps):
            raise ValueError(f"{type(self).__name__}.min_speed_mps must lie in [0, max_speed_mps), "
                             f"got {self.min_speed_mps!r}")
        if not np.isfinite(self.centre_offset_m):
            raise ValueError(f"{type(self).__name__}.centre_offset_m must be finite, "
                             f"got {self.centre_offset_m!r}")

    @property
    def front_m(self) -> float:
        """How far the body's front lies ahead of the rear axle (m)."""
        return self.centre_offset_m + self.length_m / 2

    @property
    def rear_m(self) -> float:
        """How far the body's rear lies ahead of the rear axle (m; negative: behind it)."""
        return self.centre_offset_m - self.length_m / 2

    @staticmethod
    def from_params(params) -> VehicleLimits:
        """The limits of any object that has them as attributes (a ``VehicleParams``, say),
        as a plain ``VehicleLimits``; ``min_speed_mps`` defaults to 0."""
        values = {f.name: float(getattr(params, f.name)) for f in fields(VehicleLimits)
                  if f.name != "min_speed_mps"}
        return VehicleLimits(min_speed_mps=float(getattr(params, "min_speed_mps", 0.0)), **values)
