"""The paper's scenarios (section IV.A), each built from a seed: ``build(name, seed)``."""

from __future__ import annotations

import inspect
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
# Bump when a scenario behaves differently under unchanged parameters (new traffic logic,
# other timing): ``fingerprint`` feeds dataset digests, so cached datasets are regenerated.
SCENARIOS_VERSION = 2


def fingerprint(name: str) -> dict:
    """What identifies scenario ``name``'s generator: the version and the builder's default
    parameters (so adding or changing a parameter range changes every digest that uses it)."""
    sig = inspect.signature(BUILDERS[name])
    defaults = {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}
    return {"version": SCENARIOS_VERSION, "defaults": {k: repr(v) for k, v in sorted(defaults.items())}}


def build(name: str, seed: int, **params) -> Scenario:
    """Build scenario ``name`` for ``seed``; ``params`` override the builder's keyword ranges."""
    if name not in BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIOS)}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return BUILDERS[name](seed, **params)


__all__ = ["BUILDERS", "SCENARIOS", "SCENARIOS_VERSION", "Scenario", "build", "fingerprint"]
