"""Issue 7, bad input across the entry points: an out-of-range value of each config group fails
before any work with ``<key>=<value>: <what is allowed>``; a wrong type or an unknown group
option fails at composition naming the key; the command lines exit non-zero; a corrupt
checkpoint, a dataset of another grid size and a missing dataset directory name the file and
the fix.

Cheap on purpose: values are checked in-process, with every entry point's first piece of real
work replaced by a guard that fails the test if it is reached; four short subprocesses check
the exit codes. Every override comes after ``out_dir=<tmp>``, so it wins. (Rows test_train.py, test_evaluate.py, test_config.py and test_data.py already
hold are not repeated here.)"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import lightning
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, MissingConfigException

import observenet.config as config_mod  # (importing registers the schemas)
import observenet.evaluate  # noqa: F401  (registers the first_not_none resolver)
from observenet import training
from observenet.data import datamodule as datamodule_mod
from observenet.data import generate as generate_mod
from observenet.data.format import DatasetError
from observenet.eval import closed_loop
from observenet.eval.closed_loop import EvalConfigError, EvalSpec, evaluate
from observenet.evaluate import spec_from_config
from observenet.model.system import CheckpointMismatch, ObserveNetModule
from observenet.training import ConfigError, check_config, train
from sim_pybullet import config as sim_config
from sim_pybullet import rollout as rollout_mod
from sim_pybullet.config import CONF_DIR
from sim_pybullet.scenarios import SCENARIOS

from conftest import as_dict, compose_train, message_chain, tiny_cfg

ROOT = Path(__file__).resolve().parents[1]


def compose_conf(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=overrides)


class WorkStarted(AssertionError):
    """Raised by the guards below: the entry point got past its checks."""


class _NoWork:
    def __getattr__(self, name):
        raise WorkStarted(f"work started (lightning.{name}) although the config is bad")


def _no_work(*args, **kwargs):
    raise WorkStarted("work started although the config is bad")


def _assert_names(msg: str, named: str, allowed: str) -> None:
    assert named in msg, f"{named!r} not in {msg!r}"
    assert allowed in msg, f"{allowed!r} not in {msg!r}"


# -- 1. out-of-range values, one table over the entry points ----------------------------------
# (entry point, overrides, key, bad value as the message shows it (repr), fragment of what is allowed)
CL = "closed_loop.enabled=true"
ALL_DRIVERS = ", ".join(closed_loop.DRIVERS)
ALL_SCENARIOS = ", ".join(SCENARIOS)
VALUE_ROWS = [
    # train.py: the groups test_train.py's table leaves out
    ("train", ["trainer.max_epochs=0"], "trainer.max_epochs", 0, "must be >= 1 (or -1)"),
    ("train", ["trainer.max_epochs=-3"], "trainer.max_epochs", -3, "must be >= 1 (or -1)"),
    ("train", ["callbacks.checkpoint.save_top_k=-2"], "callbacks.checkpoint.save_top_k", -2, "must be >= -1"),
    ("train", ["callbacks.checkpoint.every_n_train_steps=-5"], "callbacks.checkpoint.every_n_train_steps", -5,
     "null, 0 (off) or >= 1"),
    ("train", ["model.enc_channels=[24]"], "model.enc_channels", [24], "two channel counts >= 1"),
    ("train", ["model.enc_channels=[24,0]"], "model.enc_channels", [24, 0], "two channel counts >= 1"),
    ("train", ["model.hidden_channels=0"], "model.hidden_channels", 0, "must be an integer >= 1"),
    ("train", ["model.branch_channels=0"], "model.branch_channels", 0, "must be an integer >= 1"),
    ("train", ["model.prior_gap_s=-0.1"], "model.prior_gap_s", -0.1, "a positive number of seconds, or null"),
    ("train", ["model.prior_gap_s=0.5"], "model.prior_gap_s", 0.5, "shorter than frame_dt_s=0.5"),
    ("train", ["model.prior_gap_s=0.25"], "model.prior_gap_s", 0.25, "a multiple of the 0.1 s tick"),
    ("train", ["model.pos_weight=0"], "model.pos_weight", 0.0, "must be a finite number > 0"),
    ("train", ["model.moving_weight=-1"], "model.moving_weight", -1.0, "must be a finite number >= 0"),
    ("train", ["model.moving_weight_exponent=2.5"], "model.moving_weight_exponent", 2.5, "must be in [0, 2]"),
    ("train", ["model.weight_decay=-0.1"], "model.weight_decay", -0.1, "must be >= 0"),
    ("train", ["data.n_samples=0"], "data.n_samples", 0, "must be >= 1"),
    ("train", ["data.samples_per_shard=0"], "data.samples_per_shard", 0, "must be >= 1"),
    ("train", ["data.grid.size_m=-51.2"], "data.grid.size_m", -51.2, "must be > 0 m"),
    ("train", ["data.eval_window_stride=0"], "data.eval_window_stride", 0, "must be >= 1"),
    ("train", ["data.generate_workers=0"], "data.generate_workers", 0, "must be >= 1"),
    ("train", ["data.num_workers=-1"], "data.num_workers", -1, "must be >= 0"),
    ("train", ["data.lidar_noise_std_m=-0.1"], "data.lidar_noise_std_m", -0.1, "must be >= 0 m"),
    ("train", ["horizon_s=0"], "horizon_s", 0.0, "must be > 0 s"),
    ("train", ["horizon=2s", "frame_dt_s=0.05"], "frame_dt_s", 0.05, "must be a multiple of the 0.1 s control tick"),
    ("train", ["horizon=2s", "frame_dt_s=1.5"], "horizon_s", 2.0, "must be a multiple of frame_dt_s=1.5"),
    ("train", ["ablation.name=bogus"], "ablation.name", "bogus", "choose from none, no_kalman, next_state_only"),
    ("train", [CL, "closed_loop.drivers=[nope]"], "closed_loop.drivers", ["nope"], f"choose from {ALL_DRIVERS}"),
    ("train", [CL, "closed_loop.scenarios=[nowhere]"], "closed_loop.scenarios", ["nowhere"],
     f"choose 'all' or one of {ALL_SCENARIOS}"),
    ("train", [CL, "closed_loop.seeds=0"], "closed_loop.seeds", 0, "an integer >= 1"),
    ("train", [CL, "closed_loop.workers=0"], "closed_loop.workers", 0, "an integer >= 1"),
    ("train", [CL, "closed_loop.max_ticks=0"], "closed_loop.max_ticks", 0, "null or >= 1"),
    ("train", [CL, "closed_loop.every_n_epochs=0"], "closed_loop.every_n_epochs", 0, "null or >= 1"),
    # python -m observenet.data.generate (GenerateConfig; checks in GenerationSpec and generate())
    ("generate", ["workers=0"], "workers", 0, "must be an integer >= 1"),
    ("generate", ["num_shards=0"], "num_shards", 0, "must be an integer >= 1"),
    ("generate", ["num_shards=-2"], "num_shards", -2, "must be an integer >= 1"),
    ("generate", ["shard_index=2", "num_shards=2"], "shard_index", 2, "must be an integer in [0, num_shards=2)"),
    ("generate", ["shard_index=-1"], "shard_index", -1, "must be an integer in [0, num_shards=1)"),
    ("generate", ["+num_shard=2"], "num_shard", 2, "unknown key; did you mean num_shards?"),
    ("generate", ["grid.resolution_m=0"], "grid.resolution_m", 0, "must be > 0 m"),
    ("generate", ["grid.resolution_m=-0.8"], "grid.resolution_m", -0.8, "must be > 0 m"),
    ("generate", ["grid.size_m=0"], "grid.size_m", 0, "must be > 0 m"),
    ("generate", ["grid.size_m=abc"], "grid.size_m", "abc", "must be > 0 m"),
    ("generate", ["grid.size_m=100.5"], "grid.size_m", 100.5, "must be a whole multiple of grid.resolution_m=0.8"),
    ("generate", ["+grid.forward_offset_m=inf"], "grid.forward_offset_m", float("inf"), "must be a finite number"),
    ("generate", ["+grid.sizem=50"], "grid.sizem", 50, "unknown key; did you mean grid.size_m?"),
    ("generate", ["scenarios=[nope]"], "scenarios", ["nope"], f"valid: {ALL_SCENARIOS}"),
    ("generate", ["scenarios=[]"], "scenarios", [], f"valid: {ALL_SCENARIOS}"),
    ("generate", ["n_samples=0"], "n_samples", 0, "must be >= 1"),
    ("generate", ["samples_per_shard=0"], "samples_per_shard", 0, "must be >= 1"),
    ("generate", ["seed=-1"], "seed", -1, "must be >= 0"),
    ("generate", ["lidar_noise_std_m=-0.5"], "lidar_noise_std_m", -0.5, "must be >= 0"),
    # python -m observenet.evaluate, through spec_from_config on conf/evaluate.yaml
    ("evaluate", ["drivers=[nope]"], "drivers", ["nope"], f"choose from {ALL_DRIVERS}"),
    ("evaluate", ["drivers=[dwa,dwa]"], "drivers", ["dwa", "dwa"], "each driver once"),
    ("evaluate", ["scenario.name=nope"], "scenario", ["nope"], f"choose 'all' or one of {ALL_SCENARIOS}"),
    ("evaluate", ["seeds=0"], "seeds", 0, "an integer >= 1"),
    ("evaluate", ["first_seed=-1"], "first_seed", -1, "an integer >= 0"),
    ("evaluate", ["max_ticks=0"], "max_ticks", 0, "null or >= 1"),
    ("evaluate", ["oracle_horizon_s=-1"], "oracle_horizon_s", -1.0, "null or > 0 s"),
    ("evaluate", ["lidar_noise_std_m=-1"], "lidar_noise_std_m", -1.0, "must be >= 0 m"),
    ("evaluate", ["+temporal.offset_slow_fraction=2"], "temporal.offset_slow_fraction", 2, "must lie in [0, 1]"),
    ("evaluate", ["+temporal.gap_clearance_m=-1"], "temporal.gap_clearance_m", -1, "must be >= 0 m"),
    ("evaluate", ["+temporal.warmup_left_kerb_m=0"], "temporal.warmup_left_kerb_m", 0, "must be null or > 0 m"),
    ("evaluate", ["+temporal.offset_slow=0.5"], "temporal.offset_slow", 0.5,
     "not a field of TemporalConfig; choose from alternatives, consistency_weight_per_m, fallback,"),
    ("evaluate", ["+nmpc.horizon_steps=1"], "nmpc.horizon_steps", 1, "must be an integer >= 2"),
    ("evaluate", ["+nmpc.w_jerk=0.2"], "nmpc.w_jerk", 0.2, "not a field of NMPCConfig; choose from acceptable_tol,"),
    # python -m sim_pybullet.rollout
    ("rollout", ["scenario.name=nope"], "scenario", "nope", f"valid scenarios: all, {ALL_SCENARIOS}"),
    ("rollout", ["seeds=-4"], "seeds", -4, "an integer >= 1"),
    ("rollout", ["first_seed=-1"], "first_seed", -1, "integers >= 0"),
    ("rollout", ["out_dir=null"], "out_dir", None, "a directory path is required"),
]
# train_config: observenet.config.check_train_config, what the TrainConfig schema cannot check
# (unknown +keys, data.grid, the trainer group against Lightning, the checkpoint monitor)
CK = "callbacks.checkpoint.monitor"
TRAIN_CONFIG_ROWS = [
    ("train_config", ["data.grid.resolution_m=-0.8"], "data.grid.resolution_m", -0.8, "must be > 0 m"),
    ("train_config", ["data.grid.size_m=100.5"], "data.grid.size_m", 100.5,
     "must be a whole multiple of data.grid.resolution_m=0.8"),
    ("train_config", ["data.grid.forward_offset_m=nan"], "data.grid.forward_offset_m", float("nan"),
     "must be a finite number"),
    ("train_config", ["trainer.accelerator=tpux"], "trainer.accelerator", "tpux",
     "choose from auto, cpu, cuda, gpu, mps, tpu"),
    ("train_config", ["trainer.devices=0"], "trainer.devices", 0, "'auto' or a process count >= 1"),
    ("train_config", ["trainer.devices=[0,1]"], "trainer.devices", [0, 1], "with trainer.accelerator='cpu'"),
    ("train_config", ["trainer=gpu", "trainer.devices=0"], "trainer.devices", 0, "a device count >= 1, -1 (all)"),
    ("train_config", ["trainer.strategy=ddpp"], "trainer.strategy", "ddpp", "did you mean ddp?"),
    ("train_config", ["trainer.num_nodes=0"], "trainer.num_nodes", 0, "an integer >= 1"),
    ("train_config", ["trainer.precision=17"], "trainer.precision", "17", "bf16-mixed"),
    ("train_config", ["trainer.deterministic=maybe"], "trainer.deterministic", "maybe", "true, false or warn"),
    ("train_config", ["trainer.precision=fp16"], "trainer.precision", "fp16", "16-mixed"),
    ("train_config", ["trainer.gradient_clip_val=-1"], "trainer.gradient_clip_val", -1.0, "null or a number >= 0"),
    ("train_config", ["trainer.val_check_interval=0"], "trainer.val_check_interval", 0,
     "a fraction of the epoch in (0.0, 1.0], a batch count >= 1"),
    ("train_config", ["trainer.val_check_interval=1.5"], "trainer.val_check_interval", 1.5, "a batch count >= 1"),
    ("train_config", ["trainer.log_every_n_steps=-1"], "trainer.log_every_n_steps", -1,
     "0 (no step logging) or an integer >= 1"),
    ("train_config", ["trainer.limit_train_batches=1.5"], "trainer.limit_train_batches", 1.5,
     "a fraction in [0.0, 1.0] or a batch count >= 1"),
    ("train_config", ["trainer.limit_val_batches=-1"], "trainer.limit_val_batches", -1, "a fraction in [0.0, 1.0]"),
    ("train_config", ["trainer.fast_dev_run=-1"], "trainer.fast_dev_run", -1, "true, false or a batch count >= 0"),
    ("train_config", ["trainer.num_threads=0"], "trainer.num_threads", 0, "null or an integer >= 1"),
    ("train_config", ["+trainer.max_epoch=3"], "trainer.max_epoch", 3, "unknown key; did you mean trainer.max_epochs?"),
    ("train_config", ["+trainer.max_steps=-5"], "trainer.max_steps", -5,
     "unknown key; pass Lightning's max_steps as trainer.extra.max_steps"),
    ("train_config", ["+trainer.extra.max_steps=-5"], "trainer.extra.max_steps", -5,
     "-1 (no limit) or an integer >= 0"),
    ("train_config", ["+trainer.extra.accumulate_grad_batches=0"], "trainer.extra.accumulate_grad_batches", 0,
     "an integer >= 1"),
    ("train_config", ["+trainer.extra.max_epoch=3"], "trainer.extra.max_epoch", 3,
     "not a lightning.Trainer argument; did you mean trainer.max_epochs?"),
    ("train_config", ["+trainer.extra.max_step=3"], "trainer.extra.max_step", 3,
     "did you mean trainer.extra.max_steps?"),
    ("train_config", ["+trainer.extra.max_epochs=3"], "trainer.extra.max_epochs", 3, "set trainer.max_epochs instead"),
    ("train_config", ["+trainer.extra.logger=false"], "trainer.extra.logger", False, "set by train() from logger.name"),
    ("train_config", ["+trainer.extra.enable_checkpointing=false"], "trainer.extra.enable_checkpointing", False,
     "true (train() always adds its checkpoint callbacks)"),
    ("train_config", [f"{CK}=val/los"], CK, "val/los", "did you mean val/loss?"),
    ("train_config", [f"{CK}=test/loss"], CK, "test/loss", "a metric logged during fit"),
    ("train_config", [f"{CK}=val/iou@1s"], CK, "val/iou@1s", "lower is better"),
    ("train_config", ["horizon=2s", f"{CK}=val/mse@5s"], CK, "val/mse@5s", "val/mse@1s, val/mse@2s"),
    ("train_config", ["ablation=next_state_only", f"{CK}=val/grid_loss"], CK, "val/grid_loss",
     "lower is better: epoch, step, train/loss, train/state_loss, val/loss, val/state_loss"),
    ("train_config", ["+callbacks.checkpoint.monitr=val/loss"], "callbacks.checkpoint.monitr", "val/loss",
     "unknown key; did you mean callbacks.checkpoint.monitor?"),
    ("train_config", ["data.on_policy_data=[/nowhere/on_policy]"], "data.on_policy_data", "/nowhere/on_policy",
     "no dataset there (no meta.json): generate it with python -m observenet.data.generate driver="),
    ("train_config", ["data.drop_before_collision_s=-0.5"], "data.drop_before_collision_s", -0.5, "must be >= 0 s"),
]
VALUE_ROWS += TRAIN_CONFIG_ROWS
VALUE_ROWS += [  # train=false: the evaluation-only form of a training run (the ablation study's)
    ("train", ["train=false"], "weights", None, "train=false drives a trained model: weights=<shipped name"),
    ("train", ["train=false", "weights=h5s"], "closed_loop.enabled", False, "train=false only runs the closed loop"),
    ("train", ["train=false", "weights=h5s", "closed_loop.enabled=true", "horizon=2s"], "weights", "h5s",
     "predicts 5 s ahead, the config 2 s"),
    ("train", ["train=false", "weights=h5s", "closed_loop.enabled=true", "ablation=next_state_only"], "weights", "h5s",
     "is not a next-state-only network, ablation=next_state_only is"),
]
ERROR_CLASS = {"train": ConfigError, "train_config": config_mod.ConfigError, "generate": ValueError,
               "evaluate": EvalConfigError, "rollout": sim_config.ConfigError}


def _run_entry(entry: str, overrides: list[str], out: Path, monkeypatch) -> None:
    """The entry point's own code path up to its first real work, which is a guard here."""
    if entry == "train":
        monkeypatch.setattr(training, "L", _NoWork())  # seed_everything, the first step after the checks
        train(as_dict(compose_train(overrides)), run_dir=out)
    elif entry == "train_config":
        config_mod.check_train_config(as_dict(compose_train(overrides)))
    elif entry == "generate":
        monkeypatch.setattr(generate_mod, "generate_shard", _no_work)
        generate_mod._main(compose_conf("generate", [f"out_dir={out}", *overrides]))
    elif entry == "evaluate":
        monkeypatch.setattr(closed_loop, "run_one", _no_work)
        evaluate(spec_from_config(compose_conf("evaluate", [f"out_dir={out}", *overrides])), progress=False)
    elif entry == "rollout":
        monkeypatch.setattr(rollout_mod, "run_one", _no_work)
        rollout_mod.rollout(compose_conf("rollout", [f"out_dir={out}", *overrides]), progress=False)
    else:
        raise AssertionError(entry)


@pytest.mark.parametrize("entry,overrides,key,value,allowed", VALUE_ROWS,
                         ids=[f"{r[0]}:{' '.join(r[1])}" for r in VALUE_ROWS])
def test_out_of_range_values_fail_before_any_work_naming_key_value_and_allowed(
        entry, overrides, key, value, allowed, tmp_path, monkeypatch):
    out = tmp_path / "out"
    with pytest.raises(Exception) as info:
        _run_entry(entry, overrides, out, monkeypatch)
    assert isinstance(info.value, ERROR_CLASS[entry]), message_chain(info.value)
    msg = str(info.value)
    named = f"{key}={value!r}"
    assert msg.startswith(named if entry == "rollout" else f"{named}: "), msg  # rollout: "<key>=<value> is invalid"
    assert allowed in msg, msg
    assert not out.exists()  # nothing written: the checks ran first


def test_the_train_checks_accept_the_defaults_the_rows_change(tmp_path, monkeypatch):
    """The other side of the rows: valid values of the keys the table breaks pass check_config
    (so the rows fail for their own value, not for a check that rejects everything)."""
    check_config(as_dict(compose_train([
        "trainer.max_epochs=-1", "+trainer.extra.max_steps=100", "callbacks.checkpoint.save_top_k=-1",
        "callbacks.checkpoint.every_n_train_steps=0",
        "horizon=2s", "frame_dt_s=1.0", CL, "closed_loop.scenarios=[overtake]", "closed_loop.every_n_epochs=1",
        "closed_loop.max_ticks=1"])))
    spec_from_config(compose_conf("evaluate", ["drivers=[dwa,oracle]", "oracle_horizon_s=2", "max_ticks=1",
                                               f"out_dir={tmp_path}"])).check()
    sim_config.validate(compose_conf("rollout", [f"out_dir={tmp_path}"]), rollout_mod.DRIVERS)
    generate_mod.spec_from_config(compose_conf("generate", ["grid.size_m=51.2", "+grid.forward_offset_m=10"]))


@pytest.mark.parametrize("overrides", [
    [], ["trainer=gpu"], ["trainer=ddp"], ["trainer.devices=auto"], ["trainer.devices=2"],
    ["trainer=gpu", "trainer.devices=[0,1]"], ["trainer=gpu", "trainer.devices=-1"],
    ["trainer.precision=16"], ["trainer.precision=bf16-mixed"], ["trainer.precision=64-true"],
    ["trainer.accelerator=auto", "trainer.strategy=ddp_spawn"],
    ["trainer.val_check_interval=0.5"], ["trainer.val_check_interval=100"], ["trainer.val_check_interval=00:00:10:00"],
    ["trainer.log_every_n_steps=0"], ["trainer.gradient_clip_val=0"], ["trainer.gradient_clip_val=null"],
    ["trainer.limit_train_batches=5"], ["trainer.limit_val_batches=0"], ["trainer.fast_dev_run=2"],
    ["trainer.max_epochs=-1"], ["+trainer.extra.max_steps=-1"], ["+trainer.extra.accumulate_grad_batches=2"],
    ["+trainer.extra.gradient_clip_algorithm=value"], ["+trainer.extra.plugins=null"],
    [f"{CK}=val/mse@5s"], [f"{CK}=train/loss"], [f"{CK}=step"], ["horizon=2s", f"{CK}=val/mse@2s"],
    ["ablation=next_state_only", f"{CK}=val/state_loss"], ["data.grid.size_m=51.2"],
    ["trainer.deterministic=warn"], ["trainer.deterministic=true"],
    *([f"+experiment={p.stem}"] for p in sorted((CONF_DIR / "experiment").glob("*.yaml"))),
    *([f"study_point={p.stem}"] for p in sorted((CONF_DIR / "study_point").glob("*.yaml"))),
], ids=lambda o: " ".join(o) or "defaults")
def test_the_train_config_checks_accept_valid_settings(overrides):
    """The other side of TRAIN_CONFIG_ROWS: Lightning's valid values and every shipped experiment pass."""
    config_mod.check_train_config(as_dict(compose_train(overrides)))


E2E = [r[1] for r in TRAIN_CONFIG_ROWS if r[1][0] in (
    "trainer.precision=17", "+trainer.max_epoch=3", "+trainer.extra.max_steps=-5", f"{CK}=val/los",
    "data.grid.size_m=100.5")]


@pytest.mark.parametrize("overrides", E2E, ids=[" ".join(o) for o in E2E])
def test_train_runs_the_train_config_checks_before_any_work(overrides, tmp_path, monkeypatch):
    with pytest.raises(config_mod.ConfigError) as expected:
        config_mod.check_train_config(as_dict(compose_train(overrides)))
    with pytest.raises(ConfigError) as info:
        _run_entry("train", overrides, tmp_path / "run", monkeypatch)
    assert str(info.value) == str(expected.value)
    assert not (tmp_path / "run").exists()


def test_generate_rejects_a_fan_out_that_is_not_integers(tmp_path, monkeypatch):
    monkeypatch.setattr(generate_mod, "generate_shard", _no_work)
    spec = generate_mod.GenerationSpec(("overtake",), n_samples=10, samples_per_shard=10, seed=0)
    for kwargs, msg in [({"num_shards": 1.5}, "num_shards=1.5: must be an integer >= 1"),
                        ({"num_shards": True}, "num_shards=True: must be an integer >= 1"),
                        ({"shard_index": 0.0}, "shard_index=0.0: must be an integer in [0, num_shards=1)"),
                        ({"workers": 2.5}, "workers=2.5: must be an integer >= 1")]:
        with pytest.raises(ValueError) as info:
            generate_mod.generate(spec, tmp_path / "ds", progress=False, **kwargs)
        assert str(info.value) == msg
    assert not (tmp_path / "ds").exists()


# -- wrong types and unknown group options fail at composition, naming the key -------------------
TYPE_ROWS = [  # config, override, key, the type the schema wants
    ("train", "trainer.max_epochs=two", "trainer.max_epochs", "Integer"),
    ("train", "frame_dt_s=half", "frame_dt_s", "Float"),
    ("train", "model.enc_channels=[a,b]", "model.enc_channels", "Integer"),
    ("train", "closed_loop.seeds=abc", "closed_loop.seeds", "Integer"),
    ("train", "callbacks.progress_bar=sometimes", "callbacks.progress_bar", "not a valid bool"),
    ("generate", "workers=two", "workers", "Integer"),
    ("generate", "num_shards=1.5", "num_shards", "Integer"),
    ("generate", "grid=wide", "grid", "Dict"),
    ("evaluate", "seeds=1.5", "seeds", "Integer"),
    ("evaluate", "oracle_horizon_s=five", "oracle_horizon_s", "Float"),
    ("evaluate", "video=maybe", "video", "not a valid bool"),
    ("rollout", "first_seed=one", "first_seed", "Integer"),
]


@pytest.mark.parametrize("name,override,key,wanted", TYPE_ROWS, ids=[f"{r[0]}:{r[1]}" for r in TYPE_ROWS])
def test_wrong_types_fail_at_composition_naming_the_key(name, override, key, wanted):
    with pytest.raises(ConfigCompositionException) as info:
        compose_train([override]) if name == "train" else compose_conf(name, [override])
    assert f"override {override}" in str(info.value)
    chain = message_chain(info.value)
    assert f"full_key: {key}" in chain and wanted in chain, chain


UNKNOWN_KEY_ROWS = [  # config, override, the key (a key the schema lacks, without +: Hydra refuses it)
    ("train", "trainer.max_epoch=3", "trainer.max_epoch"),
    ("train", "trainer.max_steps=-5", "trainer.max_steps"),
    ("train", "callbacks.checkpoint.monitr=val/loss", "callbacks.checkpoint.monitr"),
    ("generate", "num_shard=2", "num_shard"),
    ("generate", "grid.sizem=50", "grid.sizem"),
]


@pytest.mark.parametrize("name,override,key", UNKNOWN_KEY_ROWS, ids=[f"{r[0]}:{r[1]}" for r in UNKNOWN_KEY_ROWS])
def test_unknown_keys_fail_at_composition_naming_the_key(name, override, key):
    with pytest.raises(ConfigCompositionException) as info:
        compose_train([override]) if name == "train" else compose_conf(name, [override])
    assert f"Could not override '{key}'" in message_chain(info.value)


OPTION_ROWS = [  # config, override, the group, its options
    ("train", "horizon=7s", "horizon", ["1s", "2s", "5s", "10s", "20s"]),
    ("train", "ablation=nope", "ablation", ["next_state_only", "no_kalman", "none"]),
    ("train", "trainer=tpu", "trainer", ["cpu", "ddp", "gpu"]),
    ("evaluate", "scenario=nope", "scenario", ["all", *SCENARIOS]),
]


@pytest.mark.parametrize("name,override,group,options", OPTION_ROWS, ids=[f"{r[0]}:{r[1]}" for r in OPTION_ROWS])
def test_unknown_group_options_fail_at_composition_listing_the_options(name, override, group, options):
    with pytest.raises(MissingConfigException) as info:
        compose_train([override]) if name == "train" else compose_conf(name, [override])
    msg = str(info.value)
    assert f"Could not find '{group}/{override.split('=')[1]}'" in msg, msg
    assert f"Available options in '{group}'" in msg and all(f"\t{o}\n" in msg + "\n" for o in options), msg


# -- 2. the command lines exit non-zero before any work (three short subprocesses) ----------------

def _cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "HYDRA_FULL_ERROR": "0"})


@pytest.mark.slow
def test_evaluate_cli_exits_2_on_a_bad_value_without_episodes(tmp_path):
    out = tmp_path / "ev"
    r = _cli("observenet.evaluate", "seeds=0", f"out_dir={out}")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "seeds=0: an integer >= 1" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "episodes.csv").exists()


@pytest.mark.parametrize("args,msg", [
    (["shard_index=2", "num_shards=2"], "shard_index=2: must be an integer in [0, num_shards=2)"),
    pytest.param(["num_shards=0"], "num_shards=0: must be an integer >= 1", marks=pytest.mark.slow),
], ids=["shard_index=2", "num_shards=0"])
def test_generate_cli_exits_2_on_a_bad_fan_out(args, msg, tmp_path):
    out = tmp_path / "ds"
    r = _cli("observenet.data.generate", *args, f"out_dir={out}", f"hydra.run.dir={tmp_path / 'hydra'}")
    assert r.returncode == 2, r.stderr[-2000:]
    assert msg in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


# -- 3. files: corrupt checkpoints, a dataset of another grid, a missing dataset -------------------

@pytest.fixture(scope="module")
def real_ckpt(tmp_path_factory) -> Path:
    """A small, valid Lightning-style checkpoint of ObserveNetModule (horizon 2 s), no training."""
    module = ObserveNetModule(horizon_s=2.0)
    path = tmp_path_factory.mktemp("ckpt") / "real.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": lightning.__version__}, path)
    return path


def write_corrupt(kind: str, real: Path, path: Path) -> Path:
    if kind == "random_bytes":
        path.write_bytes(os.urandom(4096))
    else:  # the first half of a real checkpoint, as a killed copy leaves it
        data = real.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


@pytest.fixture(params=["random_bytes", "truncated"])
def corrupt_ckpt(request, real_ckpt, tmp_path) -> Path:
    return write_corrupt(request.param, real_ckpt, tmp_path / "x.ckpt")


FIX = "use another checkpoint of the run"  # ... "(e.g. the epoch ones in the same directory) or train again"


def test_the_real_checkpoint_loads(real_ckpt):
    assert ObserveNetModule.load(real_ckpt, horizon_s=2.0).k == 4


def test_a_corrupt_checkpoint_names_the_file_and_the_fix(corrupt_ckpt):
    with pytest.raises(CheckpointMismatch) as info:
        ObserveNetModule.load(corrupt_ckpt, horizon_s=2.0)
    _assert_names(str(info.value), f"checkpoint {corrupt_ckpt} cannot be read", FIX)
    assert "corrupt or truncated" in str(info.value) and "train again" in str(info.value)


@pytest.mark.parametrize("drivers", [("dwa", "observenet"), ("no_kalman",), ("oracle",)])
def test_evaluate_rejects_a_corrupt_checkpoint_before_any_episode(corrupt_ckpt, drivers, tmp_path, monkeypatch):
    monkeypatch.setattr(closed_loop, "run_one", _no_work)
    out = tmp_path / "ev"
    spec = EvalSpec(scenarios=("overtake",), drivers=drivers, seeds=1, ckpt=str(corrupt_ckpt), out_dir=str(out))
    with pytest.raises(EvalConfigError) as info:
        evaluate(spec, progress=False)
    msg = str(info.value)
    assert msg.startswith(f"ckpt={str(corrupt_ckpt)!r}: "), msg
    _assert_names(msg, str(corrupt_ckpt), FIX)
    assert not out.exists()


def test_evaluate_accepts_the_real_checkpoint(real_ckpt, corrupt_ckpt):
    EvalSpec(scenarios=("overtake",), drivers=("dwa", "observenet", "oracle"), ckpt=str(real_ckpt)).check()
    # the training callback checks its settings before the model exists: no checkpoint read then
    EvalSpec(scenarios=("overtake",), drivers=("observenet",), ckpt=str(corrupt_ckpt)).check(need_model=False)


@pytest.mark.slow
def test_evaluate_cli_exits_2_naming_a_corrupt_checkpoint(real_ckpt, tmp_path):
    corrupt_ckpt = write_corrupt("truncated", real_ckpt, tmp_path / "x.ckpt")
    out = tmp_path / "ev"
    r = _cli("observenet.evaluate", "scenario=overtake", "drivers=[observenet]", f"ckpt={corrupt_ckpt}",
             "seeds=1", f"out_dir={out}")
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"ckpt='{corrupt_ckpt}'" in r.stderr and FIX in r.stderr and "Traceback" not in r.stderr
    assert not (out / "episodes.csv").exists()


def test_train_rejects_a_corrupt_resume_checkpoint_before_any_work(corrupt_ckpt, real_ckpt, tmp_path, monkeypatch):
    monkeypatch.setattr(training, "L", _NoWork())
    with pytest.raises(ConfigError) as info:
        train(as_dict(compose_train(["data=tiny", f"ckpt_path={corrupt_ckpt}"])), run_dir=tmp_path / "run")
    msg = str(info.value)
    assert msg.startswith(f"ckpt_path={str(corrupt_ckpt)!r}: "), msg
    _assert_names(msg, str(corrupt_ckpt), FIX)
    check_config(as_dict(compose_train(["data=tiny", f"ckpt_path={real_ckpt}"])))  # a readable one passes


def test_a_dataset_of_another_grid_names_the_dataset_and_the_fix(tiny_dataset, tmp_path):
    # the tiny dataset has 128 x 128 cells of 0.8 m; 51.2 m asks for 64 x 64 (a valid train grid)
    with pytest.raises(DatasetError) as info:
        train(tiny_cfg(tiny_dataset, tmp_path, "data.grid.size_m=51.2", "trainer.max_epochs=1"))
    msg = str(info.value)
    assert msg.startswith(str(tiny_dataset / "shard_00000" / "meta.json")), msg
    _assert_names(msg, "the dataset's grids are (128, 128) cells, the config asks for (64, 64)",
                  "point data_dir at a dataset made with this grid, or let the DataModule generate one")
    assert not (tmp_path / "checkpoints").exists()


def test_a_missing_dataset_directory_names_the_path_and_the_generate_command(tmp_path):
    missing = tmp_path / "no" / "such" / "dataset"
    c = as_dict(compose_train(["data=tiny", f"data.data_dir={missing}"]))
    dm = datamodule_mod.ObserveNetDataModule(spec=training._generation_spec(c["data"]), data_dir=str(missing),
                                             tau_i=c["tau_i"], horizon_s=2.0, frame_dt_s=c["frame_dt_s"])
    with pytest.raises(DatasetError) as info:
        dm.setup("fit")  # reading it (prepare_data not run, e.g. on another rank)
    _assert_names(str(info.value), f"dataset directory {missing} does not exist",
                  f"python -m observenet.data.generate out_dir={missing}")
    assert not missing.exists()


def test_train_generates_a_missing_data_dir_as_documented(tmp_path, monkeypatch):
    """What train.py does with a data_dir that holds no dataset: it generates the spec's dataset
    there (DataConfig: "generated and cached when data_dir has none"), it does not stop."""
    missing = tmp_path / "no" / "such" / "dataset"
    calls = []

    class Stop(Exception):
        pass

    def record(spec, out_dir, **kw):
        calls.append((spec, Path(out_dir)))
        raise Stop

    monkeypatch.setattr(datamodule_mod, "generate", record)
    with pytest.raises(Stop):
        train(tiny_cfg(missing, tmp_path / "run", "trainer.max_epochs=1"))
    assert [out for _, out in calls] == [missing]
    assert calls[0][0].n_samples == 600 and calls[0][0].scenarios == ("overtake", "side_cutoff_left")


@pytest.mark.parametrize("key, bad", [("lr", 0.0), ("pos_weight", -1.0), ("moving_weight_exponent", 2.5),
                                      ("weight_decay", -0.1), ("lr_decay_epochs", -1), ("grid_loss", "l1"),
                                      ("hidden_channels", 0), ("core", "lstm"), ("prior_flow", "lk")])
def test_train_py_and_the_module_name_a_bad_model_value_alike(key, bad):
    """One validation layer: check_config reports the module's (or network's) own check, prefixed model."""
    with pytest.raises(ConfigError) as from_train:
        check_config(as_dict(compose_train([f"model.{key}={bad}"])))
    with pytest.raises(ConfigError) as from_module:
        ObserveNetModule(grid_size_m=25.6, **{key: bad})
    assert str(from_train.value) == f"model.{from_module.value}"
    assert str(from_module.value).startswith(f"{key}={bad!r}: ")
