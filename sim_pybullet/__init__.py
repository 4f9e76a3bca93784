"""The PyBullet driving world: Ackermann racecars, a rayTestBatch lidar, scripted traffic and
the paper's six scenarios. Imports nothing from ``observenet``."""

from .state import Command, EgoState

__all__ = ["Command", "EgoState"]
