"""``train(cfg)``: the whole training run behind ``python train.py``, callable from tests.

It checks the config before any work, builds the typed objects (the dataset spec, the
DataModule, the ObserveNetModule, the Trainer), fits, tests the predictions against the
baselines on the test split, and returns the metrics. Hydra stays in ``train.py``; ``cfg`` may
be a DictConfig or a plain dict of the ``TrainConfig`` layout.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, TQDMProgressBar

from .data.dataset import frame_stride, horizon_frames, prior_gap_ticks
from .config import ConfigError, check_grid, check_train_config  # ConfigError re-exported
from .errors import is_number, need
from .model.network import ObserveNetConfig
from .model.system import ObserveNetModule, check_training_args
from .perception import GridSpec, PerceptionConfig
from .provenance import RunInfo
from .registry import DRIVERS, ablation_drivers

# The closed-loop driver that stands for "observenet" under each ablation (``observenet.registry``).
LEARNED_DRIVER = ablation_drivers()
ABLATIONS = tuple(LEARNED_DRIVER)
LOGGERS = ("csv", "tensorboard")
# glibc malloc settings of a training process and its DataLoader workers: blocks up to 32 MiB
# (glibc's largest mmap threshold) come from the heap, and up to 1 GiB of free heap stays mapped
TRAIN_MMAP_THRESHOLD_BYTES = 32 << 20
TRAIN_TRIM_THRESHOLD_BYTES = 1 << 30
# ModelConfig keys that check_training_args takes (the loss and the optimiser)
TRAINING_ARGS = tuple(inspect.signature(check_training_args).parameters)


def _container(cfg) -> dict:
    if isinstance(cfg, dict):
        return cfg
    from omegaconf import OmegaConf
    return OmegaConf.to_container(cfg, resolve=True)


def check_config(c: dict) -> None:
    """Range checks of a composed ``TrainConfig`` (types are checked by the Hydra schema)."""
    check_train_config(c)  # unknown keys, grid, trainer arguments, checkpoint monitor
    from sim_pybullet.scenarios import SCENARIOS
    d, m = c["data"], c["model"]
    for key in ("horizon_s", "frame_dt_s"):
        need(is_number(c[key]) and c[key] > 0, key, c[key], "must be > 0 s")
    try:
        frame_stride(c["frame_dt_s"])
    except ValueError:
        need(False, "frame_dt_s", c["frame_dt_s"], "must be a multiple of the 0.1 s control tick")
    try:
        horizon_frames(c["horizon_s"], c["frame_dt_s"])
    except ValueError:
        need(False, "horizon_s", c["horizon_s"], f"must be a multiple of frame_dt_s={c['frame_dt_s']}")
    need(c["tau_i"] >= 2, "tau_i", c["tau_i"], "must be >= 2 past frames")
    bad = [s for s in c["eval_scenarios"] if s not in SCENARIOS]
    need(not bad, "eval_scenarios", c["eval_scenarios"], f"choose from {', '.join(SCENARIOS)}")
    need(d["batch_size"] >= 1, "data.batch_size", d["batch_size"], "must be >= 1")
    need(d["eval_window_stride"] >= 1, "data.eval_window_stride", d["eval_window_stride"], "must be >= 1")
    need(d["num_workers"] >= 0, "data.num_workers", d["num_workers"], "must be >= 0")
    need(d["generate_workers"] >= 1, "data.generate_workers", d["generate_workers"], "must be >= 1")
    grid = check_grid(d["grid"], "data.grid")  # already checked by check_train_config: no error here
    need(grid.cells % 8 == 0, "data.grid", d["grid"], f"size_m / resolution_m must be a multiple of 8 cells, got {grid.cells}")
    try:
        PerceptionConfig(**d["perception"])
    except (TypeError, ValueError) as e:
        raise ConfigError(f"data.perception: {e}") from e
    try:  # the generation spec's own ranges, named data.<key>
        _generation_spec(d)
    except ConfigError as e:
        raise ConfigError(f"data.{e}") from e
    max_epochs = c["trainer"]["max_epochs"]
    max_steps = (c["trainer"].get("extra") or {}).get("max_steps", -1)
    need(m["lr_decay_epochs"] == 0 or max_epochs >= 1 or max_steps > 0, "model.lr_decay_epochs",
         m["lr_decay_epochs"], f"needs a finite trainer.max_epochs or trainer.extra.max_steps "
         f"(got max_epochs={max_epochs}, max_steps={max_steps}); 0: constant lr")
    try:  # the model's own ranges, named model.<key>
        check_training_args(**{k: m[k] for k in TRAINING_ARGS})
        ObserveNetConfig(grid_cells=grid.cells, tau_i=c["tau_i"], horizon_frames=1, core=m["core"],
                         enc_channels=m["enc_channels"], hidden_channels=m["hidden_channels"],
                         branch_channels=m["branch_channels"], motion_prior=m["motion_prior"],
                         prior_flow=m["prior_flow"], prior_gap_s=m["prior_gap_s"])
    except ConfigError as e:
        raise ConfigError(f"model.{e}") from e
    if m["prior_gap_s"] is not None:
        try:
            prior_gap_ticks(m["prior_gap_s"], c["frame_dt_s"])
        except ValueError:
            need(False, "model.prior_gap_s", m["prior_gap_s"],
                 f"a multiple of the 0.1 s tick shorter than frame_dt_s={c['frame_dt_s']}, or null")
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


def _closed_loop_spec(c: dict, out_dir: str = "closed_loop"):
    """The ``EvalSpec`` of the ``closed_loop`` settings: scenarios default to ``eval_scenarios``
    (all six if empty too); ``observenet`` among the drivers means the run's ablation driver."""
    from .eval.closed_loop import EvalSpec, scenario_list
    cl = c["closed_loop"]
    learned = LEARNED_DRIVER.get(c["ablation"]["name"], "observenet")
    drivers = tuple(dict.fromkeys(learned if d == "observenet" else d for d in cl["drivers"]))
    if learned == "next_state_only":  # a one-branch network predicts no grids to plan on
        drivers = tuple(d for d in drivers if not (d in DRIVERS and DRIVERS[d].plans_on_network_grids))
    return EvalSpec(scenarios=scenario_list(cl["scenarios"] or c["eval_scenarios"] or "all"), drivers=drivers,
                    seeds=cl["seeds"], first_seed=cl["first_seed"], out_dir=out_dir, workers=cl["workers"],
                    video=cl["video"], max_ticks=cl["max_ticks"])


def _generation_spec(d: dict):
    from .data.generate import GenerationSpec
    return GenerationSpec(tuple(d["scenarios"]), d["n_samples"], d["samples_per_shard"], d["seed"],
                          GridSpec(**d["grid"]), PerceptionConfig(**d["perception"]), d["lidar_noise_std_m"])


class Throughput(Callback):
    """Training samples per second and seconds per epoch, written to ``<run_dir>/timing.json``.

    ``samples`` counts every process's windows (DDP: the global batch), ``world_size`` says how
    many processes trained. ``epochs`` holds this process's epochs; a resumed run keeps the
    file's rows of the epochs finished before it and appends its own.
    """

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.epochs: list[dict[str, float]] = []
        self._earlier: list[dict] = []

    def on_train_start(self, trainer, module):
        path = self.run_dir / "timing.json"
        try:
            rows = json.loads(path.read_text()) if path.is_file() else []
        except (OSError, ValueError):
            rows = []  # unreadable: rewritten below rather than failing the run
        # the loops are restored by now (not yet in on_fit_start): current_epoch is the resumed one
        self._earlier = [r for r in rows if isinstance(r, dict) and r.get("epoch", 1 << 30) < trainer.current_epoch]
        self.on_train_epoch_start(trainer, module)  # a mid-epoch resume gets no on_train_epoch_start

    def on_train_epoch_start(self, trainer, module):
        self._t0, self._n = time.perf_counter(), 0

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self._n += batch["past_grids"].shape[0]

    def on_train_epoch_end(self, trainer, module):
        dt = time.perf_counter() - self._t0
        n = int(trainer.strategy.reduce(torch.tensor(float(self._n), device=module.device), reduce_op="sum"))
        self.epochs.append({"epoch": trainer.current_epoch, "epoch_s": dt, "samples": n,
                            "samples_per_s": n / dt if dt > 0 else float("nan"),
                            "world_size": trainer.world_size})
        if trainer.is_global_zero:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "timing.json").write_text(json.dumps(self._earlier + self.epochs, indent=1))


class FlushLogsOnCheckpoint(Callback):
    """Writes the loggers' buffered rows whenever a checkpoint is saved: the CSV logger flushes
    only every 100 steps, so a killed run would otherwise lose rows its checkpoint already covers."""

    def on_save_checkpoint(self, trainer, module, checkpoint):
        for logger in trainer.loggers:
            logger.save()  # rank-zero only inside Lightning's loggers


def _is_under(path: str, root: str) -> bool:
    return os.path.isabs(path) and os.path.commonpath([path, root]) == root


class RunDirCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` whose saved state names its files relative to the run dir, so a moved
    run dir still resumes with its best / top-k / last tracking.

    Lightning stores absolute paths (dirpath, best_model_path, kth_best_model_path,
    last_model_path, best_k_models); when dirpath no longer matches it warns, forgets the
    top-k scores and keeps a best_model_path that points to the old place. Here paths under
    the run dir are saved relative to it and resolved against the current run dir on load; a
    checkpoint of a plain ModelCheckpoint (absolute paths) is rebased from its old dirpath. A
    state whose files are not in the current run dir (another run's checkpoint) is dropped.
    """

    _PATHS = ("best_model_path", "kth_best_model_path", "last_model_path")

    def __init__(self, run_dir: str | Path, **kwargs):
        super().__init__(**kwargs)
        self.run_dir = Path(run_dir)

    @property
    def state_key(self) -> str:
        # Lightning keys the state by class name: keep ModelCheckpoint's key, so runs saved
        # before this class existed restore their checkpoint state too
        key = super().state_key
        return "ModelCheckpoint" + key[len(type(self).__qualname__):]

    def _root(self) -> str:
        return os.path.realpath(self.run_dir)  # ModelCheckpoint realpaths dirpath too

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        root = self._root()

        def rel(p):
            return os.path.relpath(p, root) if isinstance(p, str) and p and _is_under(p, root) else p
        for key in ("dirpath", *self._PATHS):
            state[key] = rel(state.get(key))
        state["best_k_models"] = {rel(p): v for p, v in state.get("best_k_models", {}).items()}
        state["paths_relative_to_run_dir"] = True
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state = dict(state_dict)
        root = self._root()
        if state.pop("paths_relative_to_run_dir", False):
            def to_abs(p):
                if isinstance(p, str) and p and not os.path.isabs(p):
                    return os.path.normpath(os.path.join(root, p))
                return p
        else:
            old = state.get("dirpath")

            def to_abs(p):
                if isinstance(p, str) and p and isinstance(old, str) and self.dirpath and _is_under(p, old):
                    return os.path.normpath(os.path.join(self.dirpath, os.path.relpath(p, old)))
                return p
        for key in ("dirpath", *self._PATHS):
            if key in state:
                state[key] = to_abs(state[key])
        state["best_k_models"] = {to_abs(p): v for p, v in state.get("best_k_models", {}).items()}
        named = [p for p in (state.get("best_model_path"), *state["best_k_models"]) if p]
        if not all(os.path.isfile(p) for p in named):
            # not this run's files (ckpt_path of another run, or deleted ones): track afresh here
            # rather than keep a best_model_path that does not exist or scores of unseen files
            warnings.warn(f"checkpoint state of {type(self).__name__}(filename={self.filename!r}) names files "
                          f"that are not in {self.dirpath}; its best/top-k tracking starts afresh")
            return
        super().load_state_dict(state)


def run_checkpoints(run_dir: Path, cb: dict) -> tuple[RunDirCheckpoint, RunDirCheckpoint]:
    """A run's two checkpoint callbacks (``cb``: the ``callbacks.checkpoint`` settings): the best
    by the monitored metric and last.ckpt after each validation, and rolling.ckpt every N training
    steps; ``ckpt_path=last`` resumes from the newer of last.ckpt and rolling.ckpt (both store
    their paths relative to run_dir: a moved run dir resumes)."""
    ckpt_dir = run_dir / "checkpoints"
    checkpoint = RunDirCheckpoint(run_dir, dirpath=ckpt_dir, filename="best-epoch{epoch:03d}-step{step:06d}",
                                  auto_insert_metric_name=False, monitor=cb["monitor"],
                                  save_top_k=cb["save_top_k"], save_last=cb["save_last"])
    rolling = RunDirCheckpoint(run_dir, dirpath=ckpt_dir, filename="rolling", save_top_k=1,
                               every_n_train_steps=cb["every_n_train_steps"] or None)
    return checkpoint, rolling


def _progress(path: Path) -> tuple[int, bool, int]:
    """(global step, is last.ckpt, epoch) of a checkpoint: the newer of last.ckpt and rolling.ckpt
    by what they hold, not by mtime, which a copy of the run dir need not keep. At the same step
    last.ckpt is the further one (saved after validation, rolling.ckpt before it)."""
    try:
        try:  # mmap: the tensors are not read
            ckpt = torch.load(path, map_location="cpu", mmap=True, weights_only=False)
        except RuntimeError:  # a file torch cannot map (legacy format)
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        return int(ckpt.get("global_step", -1)), path.name == "last.ckpt", int(ckpt.get("epoch", -1))
    except Exception as e:  # unreadable: the other one, if any
        print(f"train: cannot read {path} ({type(e).__name__}: {e}); not resuming from it", file=sys.stderr)
        return -1, False, -1


def _resolve_ckpt(ckpt_path: str | None, ckpt_dir: Path) -> str | None:
    if ckpt_path is None:
        return None
    if ckpt_path == "last":
        found = {p: _progress(p) for p in (ckpt_dir / "last.ckpt", ckpt_dir / "rolling.ckpt") if p.exists()}
        found = {p: v for p, v in found.items() if v[0] >= 0}
        if not found:
            print(f"train: ckpt_path=last but {ckpt_dir} holds no readable last.ckpt or rolling.ckpt; "
                  f"starting from scratch", file=sys.stderr)
            return None
        newest = max(found, key=found.get)
        step, _, epoch = found[newest]
        print(f"train: resuming from {newest} (epoch {epoch}, global step {step})", file=sys.stderr)
        return str(newest)
    if not Path(ckpt_path).is_file():
        raise ConfigError(f"ckpt_path={ckpt_path!r}: no such file (use 'last' to resume the run in run_dir)")
    return ckpt_path


def _spec_digest(data_dir: str | Path) -> str | None:
    """The generation spec digest a dataset's ``spec.json`` records (None without one)."""
    try:
        return json.loads((Path(data_dir) / "spec.json").read_text())["spec_digest"]
    except (OSError, ValueError, KeyError):
        return None


def _data_digest(datamodule) -> str:
    """The generation spec digest of the dataset the run reads (its ``spec.json`` when present)."""
    return _spec_digest(datamodule.data_dir) or datamodule.spec.digest()


def train(cfg, run_dir: str | Path | None = None) -> dict[str, Any]:
    """Train and test ObserveNet as ``cfg`` says; returns a dict of metrics.

    Returned keys: run_dir, n_parameters, best_checkpoint, fit (the last logged values),
    test (logged test metrics), closed_loop (the closed-loop table's rows with
    ``closed_loop.enabled``, else None), prediction_metrics (the per-step table), timing (per epoch).
    """
    c = _container(cfg)
    check_config(c)
    run_dir = Path(run_dir or c.get("run_dir") or "outputs/train/manual")
    if not c["train"]:
        return evaluate_only(c, run_dir)
    d, m, t, a = c["data"], c["model"], c["trainer"], c["ablation"]
    L.seed_everything(c["seed"], workers=True, verbose=False)
    if t.get("num_threads"):
        torch.set_num_threads(int(t["num_threads"]))
    from .malloc import keep_freed_memory
    # a training step allocates and frees tens of tensors of 1-30 MB; glibc would mmap and munmap
    # each, faulting in fresh pages every step: kept on the heap instead (docs/model.md)
    keep_freed_memory(TRAIN_MMAP_THRESHOLD_BYTES, TRAIN_TRIM_THRESHOLD_BYTES)
    next_state_only = bool(a["next_state_only"])
    horizon_s = c["frame_dt_s"] if next_state_only else c["horizon_s"]
    grid = GridSpec(**d["grid"])
    module = ObserveNetModule(
        grid_size_m=grid.size_m, grid_resolution_m=grid.resolution_m, grid_forward_offset_m=grid.forward_offset_m,
        tau_i=c["tau_i"], horizon_s=horizon_s, frame_dt_s=c["frame_dt_s"], core=m["core"],
        enc_channels=tuple(m["enc_channels"]), hidden_channels=m["hidden_channels"],
        branch_channels=m["branch_channels"], next_state_only=next_state_only,
        motion_prior=m["motion_prior"], prior_flow=m["prior_flow"], prior_gap_s=m["prior_gap_s"], grid_loss=m["grid_loss"],
        pos_weight=m["pos_weight"], focal_gamma=m["focal_gamma"], moving_weight=m["moving_weight"],
        moving_weight_exponent=m["moving_weight_exponent"], state_loss_weight=m["state_loss_weight"],
        lr=m["lr"], weight_decay=m["weight_decay"], lr_decay_epochs=m["lr_decay_epochs"])
    from .data.datamodule import ObserveNetDataModule
    datamodule = ObserveNetDataModule(
        spec=_generation_spec(d), data_dir=d["data_dir"], tau_i=c["tau_i"], horizon_s=horizon_s,
        frame_dt_s=c["frame_dt_s"], batch_size=d["batch_size"], num_workers=d["num_workers"],
        pin_memory=d["pin_memory"], split_seed=d["split_seed"], generate_workers=d["generate_workers"],
        test_scenarios=tuple(c["eval_scenarios"]), eval_window_stride=d["eval_window_stride"],
        motion_prior=m["motion_prior"] and not next_state_only, prior_flow=m["prior_flow"], prior_gap_s=m["prior_gap_s"],
        with_moving=module.uses_moving_layer,
        precompute_windows=d["precompute_windows"], extra_data_dirs=tuple(d["on_policy_data"]),
        drop_before_collision_s=d["drop_before_collision_s"])
    module.run_dir = run_dir
    init = None
    if m.get("init_from") and c["ckpt_path"] is None:  # a resume restores its own weights
        from .weights import init_from
        init = init_from(module, m["init_from"])
        print(f"train: model.init_from={m['init_from']}: {len(init['loaded'])} tensors loaded from "
              f"{init['source']}, {len(init['fresh'])} fresh\n  loaded: {', '.join(init['loaded']) or '-'}"
              f"\n  fresh: {', '.join(init['fresh']) or '-'}", file=sys.stderr)
    ckpt_dir = run_dir / "checkpoints"
    checkpoint, rolling = run_checkpoints(run_dir, c["callbacks"]["checkpoint"])
    throughput = Throughput(run_dir)
    callbacks = [checkpoint, rolling, throughput, FlushLogsOnCheckpoint()]
    if m["lr_decay_epochs"]:
        from lightning.pytorch.callbacks import LearningRateMonitor
        callbacks.append(LearningRateMonitor(logging_interval="epoch"))  # lr-Adam in the logs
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
    from .precision import training_precision
    precision = training_precision(str(t["precision"]), str(t["accelerator"]))
    if str(t["precision"]) == "auto":
        print(f"train: trainer.precision=auto -> {precision} "
              f"({'native bfloat16 on this CPU' if precision == 'bf16-mixed' else 'no native bfloat16 here'})",
              file=sys.stderr)
    trainer = L.Trainer(
        default_root_dir=str(run_dir), max_epochs=t["max_epochs"], accelerator=t["accelerator"],
        devices=t["devices"], strategy=t["strategy"], num_nodes=t["num_nodes"], precision=precision,
        limit_train_batches=t["limit_train_batches"], limit_val_batches=t["limit_val_batches"],
        limit_test_batches=t["limit_test_batches"], val_check_interval=t["val_check_interval"],
        log_every_n_steps=t["log_every_n_steps"], gradient_clip_val=t["gradient_clip_val"],
        fast_dev_run=t["fast_dev_run"], deterministic=t["deterministic"], callbacks=callbacks, logger=logger,
        enable_progress_bar=c["callbacks"]["progress_bar"], **t.get("extra", {}))
    info = RunInfo(run_dir)
    start_fields = {"data_dir": str(datamodule.data_dir), "precision": precision}
    if datamodule.extra_data_dirs:
        start_fields["on_policy_data"] = [{"data_dir": str(p), "digest": _spec_digest(p)}
                                          for p in datamodule.extra_data_dirs]
    if init is not None:
        start_fields["init_from"] = {"source": init["source"], "loaded": len(init["loaded"]),
                                     "fresh": init["fresh"]}
    resume = _resolve_ckpt(c["ckpt_path"], ckpt_dir)
    if int(os.environ.get("LOCAL_RANK", "0")) == 0:  # Lightning's rule: one generator per machine
        datamodule.prepare_data()  # generation is not training time: done before the clock starts
    info.start(data_digest=_data_digest(datamodule), **start_fields)
    t_fit = time.perf_counter()
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
    finally:
        info.add_fit_wall(time.perf_counter() - t_fit)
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


def evaluate_only(c: dict, run_dir: Path) -> dict[str, Any]:
    """``train=false``: the closed loop of the model ``weights`` as a training of ``c`` would run
    it at the end of fit, into ``<run_dir>/closed_loop/final/`` (where the sweep summary reads a
    job's results). The model's horizon and ablation must be the config's."""
    from .eval.closed_loop import evaluate
    from .model.system import read_checkpoint_hparams

    w, a = c["weights"], c["ablation"]
    need(bool(w), "weights", w, "train=false drives a trained model: weights=<shipped name or checkpoint> "
         "(the ablation study's conf/study_point/<point>.yaml sets it)")
    need(c["closed_loop"]["enabled"], "closed_loop.enabled", False, "train=false only runs the closed loop: set it true")
    hp = read_checkpoint_hparams(w)
    horizon_s = c["frame_dt_s"] if a["next_state_only"] else c["horizon_s"]
    need(bool(hp.get("next_state_only")) == bool(a["next_state_only"]), "weights", w,
         f"is {'' if hp.get('next_state_only') else 'not '}a next-state-only network, ablation={a['name']} "
         f"{'is' if a['next_state_only'] else 'is not'}")
    need(math.isclose(float(hp["horizon_s"]), horizon_s), "weights", w,
         f"predicts {hp['horizon_s']:g} s ahead, the config {horizon_s:g} s (horizon=)")
    spec = replace(_closed_loop_spec(c, out_dir=str(run_dir / "closed_loop" / "final")), ckpt=str(w))
    t0 = time.perf_counter()
    out = evaluate(spec, progress=c["callbacks"]["progress_bar"])
    return {"run_dir": str(run_dir), "n_parameters": None, "best_checkpoint": None, "fit": {}, "test": {},
            "closed_loop": out["results"], "prediction_metrics": None,
            "timing": [{"closed_loop_wall_s": time.perf_counter() - t0}]}


__all__ = ["ABLATIONS", "ConfigError", "RunDirCheckpoint", "check_config", "evaluate_only", "run_checkpoints", "train"]
