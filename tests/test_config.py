"""conf/rollout.yaml composed with Hydra's compose API, the schema's type checks and the value
checks, and the real CLI's failure on a bad scenario."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from sim_pybullet.config import CONF_DIR, ConfigError, make_config, validate
from sim_pybullet.rollout import DRIVERS, rollout
from sim_pybullet.scenarios import SCENARIOS

from conftest import message_chain

OPTIONS = ("all", *SCENARIOS)


def compose_rollout(overrides: list[str], hydra_config: bool = False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("rollout", overrides=overrides, return_hydra_config=hydra_config)


def test_scenario_group_matches_the_scenarios():
    # plus the town's routes, the evaluation's suite=town (docs/town.md), which rollouts refuse by name
    assert sorted(p.stem for p in (CONF_DIR / "scenario").glob("*.yaml")) == sorted((*OPTIONS, "town"))
    with pytest.raises(ConfigError, match=r"^scenario='town' \(scenario.name\) is unknown; valid scenarios: all, "):
        validate(compose_rollout(["scenario=town"]), DRIVERS)


def test_defaults():
    cfg = compose_rollout([])
    assert cfg.scenario.name == "all" and dict(cfg.scenario.params) == {}
    assert (cfg.driver, cfg.seeds, cfg.first_seed, cfg.plot, cfg.out_dir) == ("reference", 2, 0, True, None)


@pytest.mark.parametrize("name", OPTIONS)
def test_every_scenario_option_composes_and_validates(name, tmp_path):
    cfg = compose_rollout([f"scenario={name}", f"out_dir={tmp_path}"])
    assert cfg.scenario.name == name
    validate(cfg, DRIVERS)


def test_hydra_run_dir_is_out_dir_or_under_outputs(tmp_path):
    assert compose_rollout([f"out_dir={tmp_path}"], hydra_config=True).hydra.run.dir == str(tmp_path)
    assert compose_rollout([], hydra_config=True).hydra.run.dir.startswith("outputs/rollout/")


def test_builder_params_override():
    cfg = compose_rollout(["scenario=overtake", "+scenario.params.ego_speed_mps=[9,10]"])
    assert list(cfg.scenario.params.ego_speed_mps) == [9, 10]


BAD = [  # override, substrings the error message must contain
    ("seeds=-1", ["seeds", "-1", ">= 1"]),
    ("seeds=0", ["seeds", "0", ">= 1"]),
    ("seeds=abc", ["seeds", "abc"]),
    ("first_seed=-3", ["first_seed", "-3", ">= 0"]),
    ("driver=nope", ["driver", "nope", *DRIVERS]),
    ("scenario=nope", ["scenario", "nope", *OPTIONS]),
]


@pytest.mark.parametrize("override,expected", BAD, ids=[b[0] for b in BAD])
def test_bad_input_fails_naming_the_key(override, expected, tmp_path):
    out_dir = tmp_path / "out"
    with pytest.raises((ConfigError, HydraException, OmegaConfBaseException)) as info:
        rollout(compose_rollout([override, f"out_dir={out_dir}"]), progress=False)
    msg = message_chain(info.value)
    for s in expected:
        assert s in msg, f"{s!r} not in {msg!r}"
    assert not out_dir.exists()  # nothing started


@pytest.mark.parametrize("kwargs,expected", [
    (dict(seeds="abc"), ["seeds", "abc"]),
    (dict(plot="maybe"), ["plot"]),
    (dict(scenario="nope"), ["scenario", "nope", *OPTIONS]),
    (dict(bogus=1), ["bogus", "seeds"]),
    (dict(out_dir=None), ["out_dir"]),
])
def test_plain_kwargs_are_checked_too(kwargs, expected, tmp_path):
    kwargs.setdefault("out_dir", str(tmp_path))
    with pytest.raises((ConfigError, OmegaConfBaseException)) as info:
        rollout(make_config(**kwargs), progress=False)
    msg = message_chain(info.value)
    for s in expected:
        assert s in msg, f"{s!r} not in {msg!r}"


def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "-m", "sim_pybullet.rollout", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.slow
def test_cli_unknown_scenario_exits_non_zero_listing_choices(tmp_path):
    res = _cli(["scenario=nope"], tmp_path)
    out = res.stdout + res.stderr
    assert res.returncode != 0
    assert "scenario/nope" in out and "Available options in 'scenario'" in out
    for name in OPTIONS:
        assert name in out
    assert "Traceback" not in out


def test_cli_bad_value_exits_non_zero_with_the_message(tmp_path):
    res = _cli(["seeds=0", f"out_dir={tmp_path / 'out'}"], tmp_path)
    assert res.returncode == 2
    assert "seeds=0 is invalid" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out" / "episodes.csv").exists()
