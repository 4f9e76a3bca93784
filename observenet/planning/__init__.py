"""Planning: DWA on occupancy grids (``dwa``), the temporal planner of eqs. 7-8
(``temporal``), the EKF over predicted states (``ekf``), TOPP-RA speed profiles (``profile``)
and the ``Trajectory`` they exchange (``trajectory``). The Ackermann model itself is
``observenet.dynamics``.

``profile`` is imported on first use (toppra pulls in scipy and matplotlib, ~0.8 s).
"""

from .dwa import DWAConfig, DWAPlanner, DWAResult, ReferencePath, StatePrior, footprint_discs, obstacle_distance_field
from .ekf import AckermannEKF, EKFConfig, smooth
from .temporal import TemporalConfig, TemporalPlanner, TemporalResult
from .trajectory import Trajectory

_LAZY = {"Profile", "ProfileConfig", "SpeedProfiler", "profile_path"}

__all__ = ["AckermannEKF", "DWAConfig", "DWAPlanner", "DWAResult", "EKFConfig", "Profile",
           "ProfileConfig", "ReferencePath", "SpeedProfiler", "StatePrior", "TemporalConfig",
           "TemporalPlanner", "TemporalResult", "Trajectory", "footprint_discs",
           "obstacle_distance_field", "profile_path", "smooth"]


def __getattr__(name):
    if name in _LAZY:
        from . import profile

        return getattr(profile, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
