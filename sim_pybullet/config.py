"""Typed configuration of a rollout: dataclass schemas for Hydra's ConfigStore, and the value
checks that run before any episode starts.

``conf/rollout.yaml`` lists ``rollout_schema`` first in its defaults, so Hydra merges the yaml
and the command-line overrides into ``RolloutConfig``: a wrong type (``seeds=abc``) fails at
start-up with an error naming the key. ``validate`` then checks the values (``seeds=0``, an
unknown driver) and raises ``ConfigError`` naming the key, the bad value and what is allowed.

The ``conf/`` directory lives at the repository root, next to the package, not inside it:
``CONF_DIR`` (and ``rollout.main``'s ``config_path="../conf"``) find it relative to this file,
which works from a clone with the package installed editable (``pip install -e .``), the
project's supported install. A plain wheel install would not ship ``conf/``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from .scenarios import SCENARIOS

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
ALL_SCENARIOS = "all"  # the ``scenario`` option that runs every scenario in SCENARIOS


def default_out_dir(cfg: DictConfig) -> None:
    """Sets ``cfg.out_dir`` to Hydra's run directory where the command line leaves it unset."""
    if cfg.out_dir is None:
        from hydra.core.hydra_config import HydraConfig

        cfg.out_dir = HydraConfig.get().runtime.output_dir


@contextmanager
def exit_on_config_error(what: str, *errors: type[Exception]) -> Iterator[None]:
    """A command's bad value: ``Error in the {what} config: ...`` on stderr and exit status 2,
    with no traceback."""
    try:
        yield
    except errors as exc:
        print(f"Error in the {what} config: {exc}", file=sys.stderr)
        sys.exit(2)


class ConfigError(ValueError):
    """A configuration value is out of range or unknown; the message names the key."""


@dataclass
class ScenarioConfig:
    """One option of the ``scenario`` config group (``conf/scenario/<name>.yaml``).

    params: keyword overrides for the scenario builder, ``scenarios.build(name, seed, **params)``,
    e.g. ``+scenario.params.ego_speed_mps=[9,10]``; with ``scenario=all`` they go to every builder.
    """

    name: str = "all"
    params: Dict[str, Any] = field(default_factory=dict)


@dataclass
class RolloutConfig:
    """``python -m sim_pybullet.rollout``: run ``seeds`` seeds from ``first_seed`` of a scenario
    (or all of them) with a driver, writing ``out_dir/episodes.csv`` and one PNG per episode.

    out_dir: ``None`` means Hydra's run directory (``hydra.run.dir``, under ``outputs/``).
    """

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    driver: str = "reference"
    seeds: int = 2
    first_seed: int = 0
    out_dir: Optional[str] = None
    plot: bool = True


def _first_not_none(*values: Any) -> Any:
    return next((v for v in values if v is not None), None)


def register_configs() -> None:
    """Store the schema (``rollout_schema``) and the resolver ``conf/rollout.yaml`` uses;
    idempotent, run on import."""
    ConfigStore.instance().store(name="rollout_schema", node=RolloutConfig)
    # hydra.run.dir: ${first_not_none:${out_dir},outputs/...}: an explicit out_dir is also the
    # Hydra run dir (its .hydra/ and log then sit next to episodes.csv).
    if not OmegaConf.has_resolver("first_not_none"):
        OmegaConf.register_new_resolver("first_not_none", _first_not_none)


register_configs()


def make_config(**overrides: Any) -> DictConfig:
    """A type-checked ``RolloutConfig`` from plain keyword arguments, without Hydra;
    ``scenario`` may be a name (``make_config(scenario="overtake", seeds=1, out_dir=d)``)."""
    scenario = overrides.get("scenario")
    if isinstance(scenario, str):
        overrides["scenario"] = {"name": scenario, "params": {}}
    return to_config(overrides)


def to_config(cfg: RolloutConfig | Mapping | DictConfig) -> DictConfig:
    """Merge ``cfg`` into the schema: wrong types raise omegaconf's ValidationError naming
    the key; unknown keys raise ConfigError."""
    base = OmegaConf.structured(RolloutConfig)
    if isinstance(cfg, RolloutConfig):
        return OmegaConf.merge(base, OmegaConf.structured(cfg))
    extra = set(cfg) - set(base)
    if extra:
        raise ConfigError(f"unknown config key(s) {sorted(extra)}; valid: {', '.join(base)}")
    return OmegaConf.merge(base, cfg)


def scenario_names(name: str) -> list[str]:
    """The scenarios a ``scenario.name`` stands for."""
    return list(SCENARIOS) if name == ALL_SCENARIOS else [name]


def validate(cfg: DictConfig, drivers: Mapping[str, Any]) -> None:
    """Check values before any work starts; raises ConfigError naming key, value and what is
    allowed. ``drivers`` is the registry of driver names the rollout can build."""
    seeds = cfg.seeds
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise ConfigError(f"seeds={seeds!r} is invalid: the number of seeds per scenario must be "
                          f"an integer >= 1")
    first = cfg.first_seed
    if not isinstance(first, int) or isinstance(first, bool) or first < 0:
        raise ConfigError(f"first_seed={first!r} is invalid: seeds are integers >= 0")
    if cfg.driver not in drivers:
        raise ConfigError(f"driver={cfg.driver!r} is unknown; valid drivers: {', '.join(drivers)}")
    name = cfg.scenario.name
    if name != ALL_SCENARIOS and name not in SCENARIOS:
        raise ConfigError(f"scenario={name!r} (scenario.name) is unknown; valid scenarios: "
                          f"{ALL_SCENARIOS}, {', '.join(SCENARIOS)}")
    if not isinstance(cfg.scenario.params, Mapping):
        raise ConfigError(f"scenario.params={cfg.scenario.params!r} is invalid: must be a mapping "
                          f"of builder keyword overrides")
    if cfg.out_dir is None or not str(cfg.out_dir).strip():
        raise ConfigError(f"out_dir={cfg.out_dir!r} is invalid: a directory path is required "
                          f"(the CLI defaults it to Hydra's run dir)")


__all__ = ["ALL_SCENARIOS", "CONF_DIR", "ConfigError", "RolloutConfig", "ScenarioConfig",
           "make_config", "register_configs", "scenario_names", "to_config", "validate"]
