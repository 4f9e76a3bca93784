"""conf/train.yaml: every group option composes and validates, bad values fail naming the key,
and ``train(cfg)`` runs end to end on a tiny generated dataset."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import observenet.config  # noqa: F401  (registers the schemas)
from observenet.model import ObserveNetModule
from observenet.training import ConfigError, check_config, train
from sim_pybullet.config import CONF_DIR

from conftest import as_dict, compose_train, tiny_cfg

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {g: sorted(p.stem for p in (CONF_DIR / g).glob("*.yaml"))
          for g in ("data", "model", "trainer", "callbacks", "logger", "horizon", "ablation", "study_point")}
EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))


def test_groups_hold_what_the_design_asks_for():
    assert GROUPS["horizon"] == sorted(["1s", "2s", "5s", "10s", "20s"])
    assert GROUPS["ablation"] == ["next_state_only", "no_kalman", "none"]
    assert {"quickstart", "overtake", "opposite", "side_cutoff_left", "side_cutoff_right", "rear_passby",
            "multi_vehicle"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("group,option", [(g, o) for g, opts in GROUPS.items() for o in opts])
def test_every_group_option_composes_and_validates(group, option):
    c = as_dict(compose_train([f"{group}={option}"]))
    check_config(c)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes_and_validates(name):
    check_config(as_dict(compose_train([f"+experiment={name}"])))


def test_horizon_and_ablation_options_set_what_they_say():
    assert compose_train(["horizon=20s"]).horizon_s == 20.0
    assert compose_train([]).horizon_s == 5.0  # the paper's AMTU setting
    c = compose_train(["ablation=next_state_only"])
    assert c.ablation.next_state_only and not c.ablation.kalman
    assert compose_train(["+experiment=overtake"]).eval_scenarios == ["overtake"]


@pytest.mark.parametrize("override,key", [
    ("horizon_s=-1.0", "horizon_s"),
    ("frame_dt_s=0.25", "frame_dt_s"),
    ("horizon_s=1.2", "horizon_s"),
    ("data.scenarios=[nowhere]", "data.scenarios"),
    ("eval_scenarios=[nowhere]", "eval_scenarios"),
    ("data.grid.resolution_m=0.0", "data.grid.resolution_m"),
    ("data.grid.size_m=100.0", "data.grid"),
    ("model.grid_loss=l1", "model.grid_loss"),
    ("model.core=lstm", "model.core"),
    ("model.prior_flow=lucas_kanade", "model.prior_flow"),
    ("model.lr=-0.1", "model.lr"),
    ("trainer.max_epochs=-1", "model.lr_decay_epochs"),  # the default decay has no end to decay towards
    ("model.lr_decay_epochs=-1", "model.lr_decay_epochs"),
    ("data.batch_size=0", "data.batch_size"),
    ("tau_i=1", "tau_i"),
    ("logger.name=wandb", "logger.name"),
])
def test_out_of_range_values_name_the_key(override, key):
    c = as_dict(compose_train([override]))
    with pytest.raises(ConfigError) as e:
        check_config(c)
    assert str(e.value).startswith(key + "=")


def test_wrong_type_and_unknown_key_fail_at_composition():
    with pytest.raises(Exception, match="horizon_s"):
        compose_train(["horizon_s=five"])
    with pytest.raises(Exception, match="learning_rate"):
        compose_train(["model.learning_rate=0.1"])


@pytest.mark.slow
def test_train_py_exits_non_zero_with_the_key_before_any_work(tmp_path):
    r = subprocess.run([sys.executable, "train.py", "frame_dt_s=0.33", f"run_dir={tmp_path}",
                        f"hydra.run.dir={tmp_path}/hydra"], cwd=ROOT,  # nothing under the repo's outputs/
                       capture_output=True, text=True, timeout=120, env={**os.environ, "HYDRA_FULL_ERROR": "0"})
    assert r.returncode == 2
    assert "frame_dt_s=0.33" in r.stderr and "multiple of the 0.1 s" in r.stderr
    assert not (tmp_path / "checkpoints").exists()


def test_fast_dev_run_of_train(tiny_dataset, tmp_path):
    result = train(tiny_cfg(tiny_dataset, tmp_path, "trainer.fast_dev_run=true"))
    assert result["n_parameters"] > 10_000
    metrics = json.loads((tmp_path / "prediction_metrics.json").read_text())
    assert metrics["steps_s"] == [0.5, 1.0, 1.5, 2.0]
    for name in ("model", "copy_last", "const_vel"):
        assert set(metrics[name]) >= {"mse", "iou", "dyn_iou"} and len(metrics[name]["mse"]) == 4
    assert "test/dyn_iou@1s" in result["test"] and "test/copy_last/dyn_iou@1s" in result["test"]
    assert (tmp_path / "metrics_vs_horizon.png").stat().st_size > 10_000


def test_short_training_writes_checkpoints_that_load_without_hydra(tiny_dataset, tmp_path):
    result = train(tiny_cfg(tiny_dataset, tmp_path, "trainer.max_epochs=2", "trainer.limit_train_batches=3",
                            "trainer.limit_val_batches=2", "trainer.limit_test_batches=2"))
    assert (tmp_path / "checkpoints" / "last.ckpt").exists()
    module = ObserveNetModule.load(result["best_checkpoint"], horizon_s=2.0)
    assert module.k == 4
    assert [e["epoch"] for e in result["timing"]] == [0, 1]
    # resuming a finished run with ckpt_path=last trains the extra epoch only and keeps the old logs
    again = train(tiny_cfg(tiny_dataset, tmp_path, "trainer.max_epochs=3", "trainer.limit_train_batches=3",
                           "trainer.limit_val_batches=2", "ckpt_path=last", "run_test=false"))
    assert [e["epoch"] for e in again["timing"]] == [2]
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["version_0", "version_1"]


def test_on_policy_data_reaches_the_datamodule_and_the_run_record(tiny_dataset, tmp_path, monkeypatch):
    """``data.on_policy_data`` (DAgger): train() joins the datasets to its DataModule (whose join
    ``test_privileged.py`` tests) and records their directories and digests in run_info.json,
    which the card copies."""
    import shutil

    from observenet.data.datamodule import ObserveNetDataModule

    on_policy = tmp_path / "on_policy"
    shutil.copytree(tiny_dataset, on_policy)
    seen = []
    setup = ObserveNetDataModule.setup

    def spy(self, stage=None):
        setup(self, stage)
        seen.append((len(self.splits["train"]), self.extra_data_dirs))
    monkeypatch.setattr(ObserveNetDataModule, "setup", spy)
    cfg = tiny_cfg(tiny_dataset, tmp_path / "run", "trainer.fast_dev_run=true", "run_test=false",
                   "data.precompute_windows=false", f"data.on_policy_data=[{on_policy}]")
    train(cfg)
    info = json.loads((tmp_path / "run" / "run_info.json").read_text())
    digest = json.loads((tiny_dataset / "spec.json").read_text())["spec_digest"]
    assert info["on_policy_data"] == [{"data_dir": str(on_policy), "digest": digest}]
    n_train, extra = seen[0]
    assert extra == (on_policy,)
    from observenet.training import _generation_spec
    alone = ObserveNetDataModule(spec=_generation_spec(cfg["data"]), data_dir=str(tiny_dataset), horizon_s=2.0)
    alone.setup()
    assert n_train == 2 * len(alone.splits["train"])  # the same episodes twice


def test_next_state_only_trains_states_only(tiny_dataset, tmp_path):
    result = train(tiny_cfg(tiny_dataset, tmp_path, "ablation=next_state_only", "trainer.fast_dev_run=true"))
    metrics = json.loads((tmp_path / "prediction_metrics.json").read_text())
    assert metrics["steps_s"] == [0.5] and "model" not in metrics
    assert len(metrics["model_state_pos_err_m"]) == 1
    # the same network without the grid branches of a one-frame model
    assert result["n_parameters"] == ObserveNetModule(next_state_only=True).n_parameters
    assert result["n_parameters"] < ObserveNetModule(horizon_s=0.5).n_parameters - 10_000


def test_lr_decay_is_constant_then_a_cosine_to_zero_over_the_last_epochs():
    from types import SimpleNamespace
    module = ObserveNetModule(horizon_s=1.0, lr=3e-4, lr_decay_epochs=2)
    # 4 epochs of 10 steps: constant for epochs 0-1, half way down at step 30, 0 at the end
    module.trainer = SimpleNamespace(max_epochs=4, estimated_stepping_batches=40, global_step=0)
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    lrs = {}
    for step in range(1, 41):
        module.trainer.global_step = step
        optimizer.step()
        scheduler.step()
        lrs[step] = optimizer.param_groups[0]["lr"]
    assert lrs[20] == pytest.approx(3e-4)
    assert lrs[25] == pytest.approx(3e-4 * 0.5 * (1 + 0.7071068), rel=1e-5)
    assert lrs[30] == pytest.approx(1.5e-4)
    assert lrs[40] == pytest.approx(0.0, abs=1e-12)
    assert all(lrs[s] >= lrs[s + 1] for s in range(20, 40))
    with pytest.raises(ValueError, match="lr_decay_epochs"):
        ObserveNetModule(lr_decay_epochs=-1)


def test_lr_decay_added_on_resume_follows_the_global_step(tiny_dataset, tmp_path):
    import torch
    common = ("trainer.limit_train_batches=3", "trainer.limit_val_batches=1", "run_test=false")
    train(tiny_cfg(tiny_dataset, tmp_path, "trainer.max_epochs=1", "model.lr_decay_epochs=0", *common))
    last = tmp_path / "checkpoints" / "last.ckpt"
    saved = torch.load(last, map_location="cpu", weights_only=False)
    from observenet.model.hparams import DEFAULTS
    assert saved["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(DEFAULTS.lr)
    assert saved["lr_schedulers"] == []
    # a checkpoint without the scheduler resumed with it: the lr reaches 0 at the last step of
    # epoch 2, as if the run had started with lr_decay_epochs=2 (the scheduler's own counter would not)
    train(tiny_cfg(tiny_dataset, tmp_path, "trainer.max_epochs=3", "model.lr_decay_epochs=2",
                   "ckpt_path=last", *common))
    resumed = torch.load(last, map_location="cpu", weights_only=False)
    assert resumed["global_step"] == 9
    assert resumed["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(0.0, abs=1e-12)
    assert len(resumed["lr_schedulers"]) == 1
