"""From LBC's waypoints to a command, two ways.

``waypoint_trajectory`` (the default, ``control="nmpc"``): the waypoints, from the ego's rear
axle, are a path; TOPP-RA times it under the car's limits from the current speed, capped by the
speeds the waypoints' spacing implies, and the project's NMPC tracks the result. The same back
end as ObserveNet Control's, so the two compare on their planners alone.

``circle_fit_command`` (``control="pid"``, LBC's own): the steering angle of the circle through
the rear axle, tangent to the heading, that fits the waypoints in least squares
(``kappa = 2 sum(y d) / sum(d^2)``, ``d = x^2 + y^2``: the circle ``x^2 + y^2 = 2 y / kappa``),
``delta = atan(L kappa)``; the target speed is the mean spacing of the waypoints over their
time step. The simulator's speed loop takes the target speed, so LBC's throttle PID is not
needed; the steering is a proportional law on the fitted curvature, without LBC's PID terms.

Shapes: waypoints (W, 2) ``[x, y]`` m in the ego frame, 0.5 s apart by default.
"""

from __future__ import annotations

import numpy as np

from sim_pybullet.state import Command

from ..dynamics import VehicleLimits
from ..planning.profile import SpeedProfiler
from ..planning.trajectory import Trajectory

SPEED_CAP_MARGIN = 1.1  # TOPP-RA may run 10 % above the waypoints' own speeds, not more
MIN_SPEED_CAP_MPS = 0.5  # a cap of 0 would pin a standing car; below this it may creep


def waypoint_speeds(waypoints: np.ndarray, dt_s: float) -> np.ndarray:
    """(W,) the speed each waypoint implies: the distance from the one before (the rear axle
    for the first) over ``dt_s``."""
    pts = np.vstack([np.zeros((1, 2)), np.asarray(waypoints, np.float64)])
    return np.linalg.norm(np.diff(pts, axis=0), axis=1) / dt_s


def waypoint_trajectory(waypoints: np.ndarray, dt_s: float, v0_mps: float, profiler: SpeedProfiler
                        ) -> tuple[Trajectory, bool]:
    """The TOPP-RA-timed trajectory along the rear axle and the ``waypoints``; and whether the
    profile fell back (``Profile.fallback``)."""
    pts = np.vstack([np.zeros((1, 2)), np.asarray(waypoints, np.float64)])
    v = waypoint_speeds(waypoints, dt_s)
    cap = np.maximum(np.concatenate([v[:1], v]) * SPEED_CAP_MARGIN, MIN_SPEED_CAP_MPS)
    prof = profiler.profile(pts, v0_mps, v_cap_mps=cap)
    return prof.to_trajectory("ego"), prof.fallback


def circle_fit_command(waypoints: np.ndarray, dt_s: float, limits: VehicleLimits) -> Command:
    """LBC's controller: the fitted circle's steering angle and the waypoints' mean speed."""
    w = np.asarray(waypoints, np.float64)
    d = (w ** 2).sum(1)
    kappa = 2.0 * float((w[:, 1] * d).sum()) / max(float((d ** 2).sum()), 1e-9)
    delta = float(np.clip(np.arctan(limits.wheelbase_m * kappa), -limits.max_steer_rad, limits.max_steer_rad))
    v = float(np.clip(waypoint_speeds(w, dt_s).mean(), limits.min_speed_mps, limits.max_speed_mps))
    return Command(v, delta)


__all__ = ["circle_fit_command", "waypoint_speeds", "waypoint_trajectory"]
