"""The paper's scenarios (section IV.A), each built from a seed: ``build(name, seed)``."""

from __future__ import annotations

from typing import Callable

from . import multi_vehicle, opposite, overtake, rear_passby, side_cutoff
from .base import Scenario

BUILDERS: dict[str, Callable[..., Scenario]] = {
    "overtake": overtake.build,
    "opposite": opposite.build,
    "side_cutoff_left": side_cutoff.build_left,
    "side_cutoff_right": side_cutoff.build_right,
    "rear_passby": rear_passby.build,
    "multi_vehicle": multi_vehicle.build,
}
SCENARIOS: tuple[str, ...] = tuple(BUILDERS)


def build(name: str, seed: int, **params) -> Scenario:
    """Build scenario ``name`` for ``seed``; ``params`` override the builder's keyword ranges."""
    if name not in BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIOS)}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return BUILDERS[name](seed, **params)


__all__ = ["BUILDERS", "SCENARIOS", "Scenario", "build"]
