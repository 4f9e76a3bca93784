"""``train(cfg)``: the whole training run behind ``python train.py``, callable from tests.

It checks the config before any work, builds the typed objects (the dataset spec, the
DataModule, the ObserveNetModule, the Trainer), fits, tests the predictions against the
baselines on the test split, and returns the metrics. Hydra stays in ``train.py``; ``cfg`` may
be a DictConfig or a plain dict of the ``TrainConfig`` layout.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, TQDMProgressBar

from .data.dataset import frame_stride, horizon_frames
from .model.system import GRID_LOSSES, ObserveNetModule
from .perception import GridSpec, PerceptionConfig

ABLATIONS = ("none", "no_kalman", "next_state_only")
LOGGERS = ("csv", "tensorboard")
CORES = ("convgru", "gru")


class ConfigError(ValueError):
    """A config value that is out of range; the message names the key."""


def _container(cfg) -> dict:
    if isinstance(cfg, dict):
        return cfg
    from omegaconf import OmegaConf
    return OmegaConf.to_container(cfg, resolve=True)


def check_config(c: dict) -> None:
    """Range checks of a composed ``TrainConfig`` (types are checked by the Hydra schema)."""
    def need(ok: bool, key: str, value, allowed: str):
        if not ok:
            raise ConfigError(f"{key}={value!r}: {allowed}")

    from sim_pybullet.scenarios import SCENARIOS
    d, m, t = c["data"], c["model"], c["trainer"]
    for key in ("horizon_s", "frame_dt_s"):
        need(isinstance(c[key], (int, float)) and math.isfinite(c[key]) and c[key] > 0, key, c[key], "must be > 0 s")
    try:
        frame_stride(c["frame_dt_s"])
    except ValueError:
        need(False, "frame_dt_s", c["frame_dt_s"], "must be a multiple of the 0.1 s control tick")
    try:
        horizon_frames(c["horizon_s"], c["frame_dt_s"])
    except ValueError:
        need(False, "horizon_s", c["horizon_s"], f"must be a multiple of frame_dt_s={c['frame_dt_s']}")
    need(c["tau_i"] >= 2, "tau_i", c["tau_i"], "must be >= 2 past frames")
    bad = [s for s in d["scenarios"] if s not in SCENARIOS]
    need(not bad and len(d["scenarios"]) > 0, "data.scenarios", d["scenarios"], f"choose from {', '.join(SCENARIOS)}")
    bad = [s for s in c["eval_scenarios"] if s not in SCENARIOS]
    need(not bad, "eval_scenarios", c["eval_scenarios"], f"choose from {', '.join(SCENARIOS)}")
    need(d["n_samples"] >= 1, "data.n_samples", d["n_samples"], "must be >= 1")
    need(d["samples_per_shard"] >= 1, "data.samples_per_shard", d["samples_per_shard"], "must be >= 1")
    need(d["batch_size"] >= 1, "data.batch_size", d["batch_size"], "must be >= 1")
    need(d["eval_window_stride"] >= 1, "data.eval_window_stride", d["eval_window_stride"], "must be >= 1")
    need(d["num_workers"] >= 0, "data.num_workers", d["num_workers"], "must be >= 0")
    need(d["generate_workers"] >= 1, "data.generate_workers", d["generate_workers"], "must be >= 1")
    need(d["lidar_noise_std_m"] >= 0, "data.lidar_noise_std_m", d["lidar_noise_std_m"], "must be >= 0 m")
    for key in ("size_m", "resolution_m"):
        need(d["grid"][key] > 0, f"data.grid.{key}", d["grid"][key], "must be > 0 m")
    try:
        grid = GridSpec(**d["grid"])
    except (TypeError, ValueError) as e:
        raise ConfigError(f"data.grid: {e}") from e
    need(grid.cells % 8 == 0, "data.grid", d["grid"], f"size_m / resolution_m must be a multiple of 8 cells, got {grid.cells}")
    try:
        PerceptionConfig(**d["perception"])
    except (TypeError, ValueError) as e:
        raise ConfigError(f"data.perception: {e}") from e
    need(m["core"] in CORES, "model.core", m["core"], f"choose from {', '.join(CORES)}")
    need(m["grid_loss"] in GRID_LOSSES, "model.grid_loss", m["grid_loss"], f"choose from {', '.join(GRID_LOSSES)}")
    for key in ("lr", "pos_weight", "state_loss_weight"):
        need(m[key] > 0 and math.isfinite(m[key]), f"model.{key}", m[key], "must be a finite number > 0")
    need(m["weight_decay"] >= 0, "model.weight_decay", m["weight_decay"], "must be >= 0")
    need(len(m["enc_channels"]) == 2 and all(x >= 1 for x in m["enc_channels"]), "model.enc_channels",
         m["enc_channels"], "two channel counts >= 1")
    for key in ("hidden_channels", "branch_channels"):
        need(m[key] >= 1, f"model.{key}", m[key], "must be >= 1")
    need(t["max_epochs"] >= 1 or t["max_epochs"] == -1, "trainer.max_epochs", t["max_epochs"], "must be >= 1 (or -1)")
    need(c["logger"]["name"] in LOGGERS, "logger.name", c["logger"]["name"], f"choose from {', '.join(LOGGERS)}")
    ck = c["callbacks"]["checkpoint"]
    need(ck["save_top_k"] >= -1, "callbacks.checkpoint.save_top_k", ck["save_top_k"],
         "must be >= -1 (-1 keeps every checkpoint, 0 none)")
    need(ck["every_n_train_steps"] is None or ck["every_n_train_steps"] >= 0,
         "callbacks.checkpoint.every_n_train_steps", ck["every_n_train_steps"], "null, 0 (off) or >= 1")
    ckpt_path = c.get("ckpt_path")
    if ckpt_path not in (None, "last") and Path(ckpt_path).is_file():
        # a corrupt file fails here, not in Lightning's restore after the dataset is prepared
        from .model.system import CheckpointMismatch, read_checkpoint_hparams
        try:
            read_checkpoint_hparams(ckpt_path)
        except CheckpointMismatch as e:
            raise ConfigError(f"ckpt_path={ckpt_path!r}: {e}") from e
    a = c["ablation"]
    need(a["name"] in ABLATIONS, "ablation.name", a["name"], f"choose from {', '.join(ABLATIONS)}")
    cl = c.get("closed_loop") or {}
    if cl.get("enabled"):
        from .eval.closed_loop import EvalConfigError
        try:
            _closed_loop_spec(c).check(need_model=False)
        except EvalConfigError as e:
            msg = str(e)  # EvalSpec names evaluate's key, scenario; here it is closed_loop.scenarios
            msg = "scenarios=" + msg[len("scenario="):] if msg.startswith("scenario=") else msg
            raise ConfigError(f"closed_loop.{msg}") from e
        need(cl.get("every_n_epochs") is None or cl["every_n_epochs"] >= 1, "closed_loop.every_n_epochs",
             cl.get("every_n_epochs"), "null or >= 1")


# The closed-loop driver that stands for "observenet" under each ablation.
LEARNED_DRIVER = {"none": "observenet", "no_kalman": "no_kalman", "next_state_only": "next_state_only"}


def _closed_loop_spec(c: dict, out_dir: str = "closed_loop"):
    """The ``EvalSpec`` of the ``closed_loop`` settings: scenarios default to ``eval_scenarios``
    (all six if empty too); ``observenet`` among the drivers means the run's ablation driver."""
    from .eval.closed_loop import EvalSpec, scenario_list
    cl = c["closed_loop"]
    learned = LEARNED_DRIVER.get(c["ablation"]["name"], "observenet")
    drivers = tuple(dict.fromkeys(learned if d == "observenet" else d for d in cl["drivers"]))
    if learned == "next_state_only":  # a one-branch network predicts no grids to plan on
        drivers = tuple(d for d in drivers if d not in ("observenet", "no_kalman"))
    return EvalSpec(scenarios=scenario_list(cl["scenarios"] or c["eval_scenarios"] or "all"), drivers=drivers,
                    seeds=cl["seeds"], first_seed=cl["first_seed"], out_dir=out_dir, workers=cl["workers"],
                    video=cl["video"], max_ticks=cl["max_ticks"])


def _generation_spec(d: dict):
    from .data.generate import GenerationSpec
    return GenerationSpec(tuple(d["scenarios"]), d["n_samples"], d["samples_per_shard"], d["seed"],
                          GridSpec(**d["grid"]), PerceptionConfig(**d["perception"]), d["lidar_noise_std_m"])


class Throughput(Callback):
    """Training samples per second and seconds per epoch, written to ``<run_dir>/timing.json``."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.epochs: list[dict[str, float]] = []

    def on_train_epoch_start(self, trainer, module):
        self._t0, self._n = time.perf_counter(), 0

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self._n += batch["past_grids"].shape[0]

    def on_train_epoch_end(self, trainer, module):
        dt = time.perf_counter() - self._t0
        self.epochs.append({"epoch": trainer.current_epoch, "epoch_s": dt, "samples": self._n,
                            "samples_per_s": self._n / dt if dt > 0 else float("nan")})
        if trainer.is_global_zero:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "timing.json").write_text(json.dumps(self.epochs, indent=1))


def _resolve_ckpt(ckpt_path: str | None, ckpt_dir: Path) -> str | None:
    if ckpt_path is None:
        return None
    if ckpt_path == "last":
        found = [p for p in (ckpt_dir / "last.ckpt", ckpt_dir / "rolling.ckpt") if p.exists()]
        if not found:
            print(f"train: ckpt_path=last but {ckpt_dir} holds no last.ckpt or rolling.ckpt; "
                  f"starting from scratch", file=sys.stderr)
            return None
        newest = max(found, key=lambda p: p.stat().st_mtime)
        print(f"train: resuming from {newest}", file=sys.stderr)
        return str(newest)
    if not Path(ckpt_path).is_file():
        raise ConfigError(f"ckpt_path={ckpt_path!r}: no such file (use 'last' to resume the run in run_dir)")
    return ckpt_path


def train(cfg, run_dir: str | Path | None = None) -> dict[str, Any]:
    """Train and test ObserveNet as ``cfg`` says; returns a dict of metrics.

    Returned keys: run_dir, n_parameters, best_checkpoint, fit (the last logged values),
    test (logged test metrics), closed_loop (the closed-loop table's rows with
    ``closed_loop.enabled``, else None), prediction_metrics (the per-step table), timing (per epoch).
    """
    c = _container(cfg)
    check_config(c)
    run_dir = Path(run_dir or c.get("run_dir") or "outputs/train/manual")
    d, m, t, a = c["data"], c["model"], c["trainer"], c["ablation"]
    L.seed_everything(c["seed"], workers=True, verbose=False)
    if t.get("num_threads"):
        torch.set_num_threads(int(t["num_threads"]))
    next_state_only = bool(a["next_state_only"])
    horizon_s = c["frame_dt_s"] if next_state_only else c["horizon_s"]
    from .data.datamodule import ObserveNetDataModule
    datamodule = ObserveNetDataModule(
        spec=_generation_spec(d), data_dir=d["data_dir"], tau_i=c["tau_i"], horizon_s=horizon_s,
        frame_dt_s=c["frame_dt_s"], batch_size=d["batch_size"], num_workers=d["num_workers"],
        pin_memory=d["pin_memory"], split_seed=d["split_seed"], generate_workers=d["generate_workers"],
        test_scenarios=tuple(c["eval_scenarios"]), eval_window_stride=d["eval_window_stride"],
        motion_prior=m["motion_prior"] and not next_state_only)
    grid = GridSpec(**d["grid"])
    module = ObserveNetModule(
        grid_size_m=grid.size_m, grid_resolution_m=grid.resolution_m, grid_forward_offset_m=grid.forward_offset_m,
        tau_i=c["tau_i"], horizon_s=horizon_s, frame_dt_s=c["frame_dt_s"], core=m["core"],
        enc_channels=tuple(m["enc_channels"]), hidden_channels=m["hidden_channels"],
        branch_channels=m["branch_channels"], next_state_only=next_state_only,
        motion_prior=m["motion_prior"], grid_loss=m["grid_loss"],
        pos_weight=m["pos_weight"], focal_gamma=m["focal_gamma"], state_loss_weight=m["state_loss_weight"],
        lr=m["lr"], weight_decay=m["weight_decay"])
    module.run_dir = run_dir
    ckpt_dir = run_dir / "checkpoints"
    cb = c["callbacks"]["checkpoint"]
    # the best by the monitored metric and last.ckpt after each validation, and rolling.ckpt every N
    # training steps; ckpt_path=last resumes from the newer of last.ckpt and rolling.ckpt
    checkpoint = ModelCheckpoint(dirpath=ckpt_dir, filename="best-epoch{epoch:03d}-step{step:06d}",
                                 auto_insert_metric_name=False, monitor=cb["monitor"], save_top_k=cb["save_top_k"],
                                 save_last=cb["save_last"])
    rolling = ModelCheckpoint(dirpath=ckpt_dir, filename="rolling", save_top_k=1,
                              every_n_train_steps=cb["every_n_train_steps"] or None)
    throughput = Throughput(run_dir)
    callbacks = [checkpoint, rolling, throughput]
    if c["callbacks"]["progress_bar"]:
        callbacks.append(TQDMProgressBar(refresh_rate=10))
    closed_loop = None
    if (c.get("closed_loop") or {}).get("enabled"):
        from .eval.callback import ClosedLoopEvaluation
        spec = _closed_loop_spec(c)
        closed_loop = ClosedLoopEvaluation(
            scenarios=spec.scenarios, drivers=spec.drivers, seeds=spec.seeds, first_seed=spec.first_seed,
            out_dir=run_dir / "closed_loop", every_n_epochs=c["closed_loop"]["every_n_epochs"],
            workers=spec.workers, video=spec.video, max_ticks=spec.max_ticks,
            progress=c["callbacks"]["progress_bar"])
        callbacks.append(closed_loop)
    if c["logger"]["name"] == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger
        logger = TensorBoardLogger(save_dir=str(run_dir), name="logs")
    else:
        from lightning.pytorch.loggers import CSVLogger
        logger = CSVLogger(save_dir=str(run_dir), name="logs")  # a new version_N per (re)start
    trainer = L.Trainer(
        default_root_dir=str(run_dir), max_epochs=t["max_epochs"], accelerator=t["accelerator"],
        devices=t["devices"], strategy=t["strategy"], num_nodes=t["num_nodes"], precision=t["precision"],
        limit_train_batches=t["limit_train_batches"], limit_val_batches=t["limit_val_batches"],
        limit_test_batches=t["limit_test_batches"], val_check_interval=t["val_check_interval"],
        log_every_n_steps=t["log_every_n_steps"], gradient_clip_val=t["gradient_clip_val"],
        fast_dev_run=t["fast_dev_run"], deterministic=t["deterministic"], callbacks=callbacks, logger=logger,
        enable_progress_bar=c["callbacks"]["progress_bar"], **t.get("extra", {}))
    trainer.fit(module, datamodule=datamodule, ckpt_path=_resolve_ckpt(c["ckpt_path"], ckpt_dir))
    fit_metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    best = checkpoint.best_model_path or None
    test_metrics: dict[str, float] = {}
    if c["run_test"]:
        if best and not t["fast_dev_run"]:
            module = ObserveNetModule.load_from_checkpoint(best, map_location="cpu")
            module.run_dir = run_dir
        out = trainer.test(module, datamodule=datamodule, verbose=False)
        test_metrics = {k: float(v) for k, v in (out[0] if out else {}).items()}
    final = closed_loop.results.get("final") if closed_loop is not None else None
    return {"run_dir": str(run_dir), "n_parameters": module.n_parameters, "best_checkpoint": best,
            "fit": fit_metrics, "test": test_metrics,
            "closed_loop": final["results"] if final else None,
            "prediction_metrics": getattr(module, "prediction_metrics", None), "timing": throughput.epochs}


__all__ = ["ABLATIONS", "ConfigError", "check_config", "train"]
