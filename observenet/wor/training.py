"""World on Rails' training stages, behind ``python -m observenet.wor.train``.

``stage=values``: the backup's action values for a seeded subset of a format-2 dataset's windows
(``observenet.wor.labels.run_values``, cached by the digest of its settings). ``stage=policy``:
the distilled policy (``observenet.wor.policy``) trained by Lightning on those values in
``run_dir``, resumable with ``ckpt_path=last``, as the other trainings.

``stage=ego_model``: the random-action transitions (``observenet.wor.transitions``, cached by
their spec's digest), the fit of ``EgoParams`` on all but the held-out episodes
(``observenet.wor.ego_model.fit_ego_model``), and the report: the multi-step rollout error on
the held-out episodes' windows of the fit and of eq. 2 with the nominal ``VehicleLimits``. The
output directory (default ``<cache_root()>/wor/ego_model/<digest>``, the digest of the
transitions' and the fit's settings) receives ``ego_params.json`` (``EgoParams.to_dict``, what
the ``wor_values`` driver reads) and ``report.json``. A run whose directory holds the report of
the same digest returns that report without work; a killed run resumes at the first episode not
yet recorded.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..errors import ConfigError, need
from .config import BackupConfig, EgoFitConfig, PolicyConfig, TransitionSpec, ValuesConfig

STAGES = ("ego_model", "values", "policy")
PARAMS_FILE, REPORT_FILE = "ego_params.json", "report.json"


def _typed(cls, values: dict, key: str):
    """``cls(**values)`` with a bad value's error naming ``<key>.<field>``."""
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{key}.{exc}") from None
    except TypeError as exc:  # an unknown field (the schema stops these on the command line)
        raise ConfigError(f"{key}: {exc}") from None


def settings_from_config(c: dict) -> tuple[str, TransitionSpec, EgoFitConfig]:
    """The stage and the typed settings of a composed ``WORTrainConfig`` (a plain dict)."""
    from ..config import WORTrainConfig, check_keys

    check_keys(c, WORTrainConfig)
    need(c["stage"] in STAGES, "stage", c["stage"], f"choose from {', '.join(STAGES)}")
    fit = dict(c["fit"], frozen=tuple(c["fit"]["frozen"]))
    return c["stage"], _typed(TransitionSpec, dict(c["transitions"]), "transitions"), _typed(EgoFitConfig, fit, "fit")


def values_settings(c: dict) -> tuple[BackupConfig, ValuesConfig]:
    """The backup's and the values stage's typed settings of a composed ``WORTrainConfig``."""
    b = dict(c["backup"])
    for key in ("rows", "cols"):
        b[key] = None if b[key] is None else tuple(b[key])
    b["target_speeds_mps"] = tuple(b["target_speeds_mps"])
    return _typed(BackupConfig, b, "backup"), _typed(ValuesConfig, dict(c["values"]), "values")


def policy_settings(c: dict) -> PolicyConfig:
    return _typed(PolicyConfig, dict(c["policy"], channels=tuple(c["policy"]["channels"])), "policy")


def ego_model_digest(transitions: TransitionSpec, fit: EgoFitConfig) -> str:
    from .transitions import spec_digest

    blob = json.dumps({"transitions": spec_digest(transitions), "fit": asdict(fit)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def run_ego_model(transitions: TransitionSpec, fit: EgoFitConfig, out_dir: str | Path | None = None, *,
                  transitions_dir: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """The ``ego_model`` stage; returns the report (also ``<out_dir>/report.json``)."""
    from ..data.generate import cache_root
    from .ego_model import EgoModel, EgoParams, fit_ego_model, rollout_error
    from .transitions import collect, spec_digest

    digest = ego_model_digest(transitions, fit)
    out = Path(out_dir) if out_dir is not None else cache_root() / "wor" / "ego_model" / digest
    report_path = out / REPORT_FILE
    if report_path.exists():
        done = json.loads(report_path.read_text())
        if done.get("digest") == digest and (out / PARAMS_FILE).exists():
            return {**done, "out_dir": str(out), "cached": True}
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = collect(transitions, transitions_dir, progress=progress)
    collect_s = time.perf_counter() - t0
    n_held = max(1, math.ceil(fit.holdout_fraction * transitions.episodes))
    need(transitions.episodes > n_held, "transitions.episodes", transitions.episodes,
         f"must exceed the {n_held} held-out episodes (fit.holdout_fraction={fit.holdout_fraction})")
    split = transitions.episodes - n_held  # the episodes are i.i.d. draws: the last ones are held out
    try:
        train_s, train_a = data.windows(fit.rollout_steps, slice(0, split))
        held_s, held_a = data.windows(fit.rollout_steps, slice(split, None))
    except ValueError as exc:
        raise ConfigError(f"fit.{exc}") from None
    t0 = time.perf_counter()
    model, rep = fit_ego_model(train_s, train_a, data.dt_s, fit, progress=progress)
    fit_s = time.perf_counter() - t0
    nominal = EgoModel()
    report = {
        "digest": digest, "transitions_digest": spec_digest(transitions),
        "transitions": asdict(transitions), "fit": asdict(fit), "dt_s": data.dt_s,
        "episodes": {"fit": split, "held_out": n_held},
        "windows": {"fit": len(train_s), "held_out": len(held_s)},
        "transitions_count": int(data.actions.shape[0] * data.actions.shape[1]),
        "params_nominal": EgoParams.nominal().to_dict(), "params": rep.params.to_dict(),
        "held_out": {"nominal": rollout_error(nominal, held_s, held_a, data.dt_s).to_dict(),
                     "fitted": rollout_error(model, held_s, held_a, data.dt_s).to_dict()},
        "fit_data": {"nominal": rep.error_initial.to_dict(), "fitted": rep.error_final.to_dict()},
        "loss_first_last": [rep.losses[0], rep.losses[-1]] if rep.losses else [],
        "wall_s": {"collect": collect_s, "fit": fit_s},
    }
    _write_json(out / PARAMS_FILE, rep.params.to_dict())
    _write_json(report_path, report)  # last: its presence marks the stage done
    return {**report, "out_dir": str(out), "cached": False}


def load_ego_params(path: str | Path):
    """The ``EgoParams`` of an ``ego_params.json`` (or of the directory holding one)."""
    from .ego_model import EgoParams

    p = Path(path)
    if p.is_dir():
        p = p / PARAMS_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file (python -m observenet.wor.train stage=ego_model writes one)")
    try:
        return EgoParams.from_dict(json.loads(p.read_text()), str(p))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc})") from None


def run_policy(c: dict, run_dir: str | Path | None = None) -> dict[str, Any]:
    """The ``policy`` stage of a composed ``WORTrainConfig`` ``c``: the values (``values_dir``,
    else the values stage's cache of the same settings, computed first when missing), then the
    Lightning fit in ``run_dir``. Returns the run dir, the best checkpoint and the last metrics."""
    import lightning as L
    import torch
    from lightning.pytorch.loggers import CSVLogger
    from torch.utils.data import DataLoader

    from ..config import check_grid, check_trainer
    from ..precision import training_precision
    from ..provenance import RunInfo
    from ..training import Throughput, _resolve_ckpt, run_checkpoints
    from .labels import load_values, open_windows, run_values
    from .policy import PolicyWindows, WORPolicyModule

    check_grid(c["data"]["grid"], "data.grid")
    check_trainer(c["trainer"])
    backup, values = values_settings(c)
    pol = policy_settings(c)
    run_dir = Path(run_dir or c.get("run_dir") or "outputs/wor/policy")
    if c["values_dir"] is None:
        values_dir = run_values(c["data"], backup, values, tau_i=c["tau_i"], frame_dt_s=c["frame_dt_s"],
                                ego_params=c["ego_params"], progress=c["progress_bar"])["out_dir"]
    else:
        values_dir = c["values_dir"]
    logged = load_values(values_dir)
    L.seed_everything(c["seed"], workers=True, verbose=False)
    t = c["trainer"]
    if t.get("num_threads"):
        torch.set_num_threads(int(t["num_threads"]))
    splits, dm = open_windows(c["data"], tau_i=c["tau_i"], frame_dt_s=c["frame_dt_s"],
                              steps=int(logged.meta["settings"]["values"]["steps"]), with_privileged=False)
    data = {name: PolicyWindows(splits[name], *logged.of_split(name)) for name in ("train", "val")}
    need(len(data["train"]) > 0, "values_dir", values_dir, "holds no training sample")
    d = c["data"]
    loaders = {name: DataLoader(ds, batch_size=d["batch_size"], shuffle=name == "train", num_workers=d["num_workers"],
                                persistent_workers=d["num_workers"] > 0) for name, ds in data.items()}
    grid = splits["train"].grid
    module = WORPolicyModule(actions=logged.actions.tolist(), tau_i=c["tau_i"], frame_dt_s=c["frame_dt_s"],
                             grid_size_m=grid.size_m, grid_resolution_m=grid.resolution_m, channels=pol.channels,
                             hidden=pol.hidden, lr=pol.lr, temperature=pol.temperature,
                             brake_probability=pol.brake_probability)
    checkpoint, rolling = run_checkpoints(run_dir, c["callbacks"]["checkpoint"])
    has_val = len(data["val"]) > 0
    trainer = L.Trainer(
        default_root_dir=str(run_dir), max_epochs=t["max_epochs"], accelerator=t["accelerator"],
        devices=t["devices"], strategy=t["strategy"], num_nodes=t["num_nodes"],
        precision=training_precision(str(t["precision"]), str(t["accelerator"])),
        limit_train_batches=t["limit_train_batches"], limit_val_batches=t["limit_val_batches"] if has_val else 0,
        val_check_interval=t["val_check_interval"], log_every_n_steps=t["log_every_n_steps"],
        gradient_clip_val=t["gradient_clip_val"], fast_dev_run=t["fast_dev_run"], deterministic=t["deterministic"],
        callbacks=[checkpoint, rolling, Throughput(run_dir)], logger=CSVLogger(save_dir=str(run_dir), name="logs"),
        enable_progress_bar=c["callbacks"]["progress_bar"], **t.get("extra", {}))
    info = RunInfo(run_dir)
    info.start(data_digest=logged.meta["settings"]["dataset"], wor_values=str(values_dir),
               wor_values_digest=logged.meta["digest"])
    t0 = time.perf_counter()
    try:
        trainer.fit(module, train_dataloaders=loaders["train"], val_dataloaders=loaders["val"] if has_val else None,
                    ckpt_path=_resolve_ckpt(c["ckpt_path"], run_dir / "checkpoints"))
    finally:
        info.add_fit_wall(time.perf_counter() - t0)
    return {"run_dir": str(run_dir), "values_dir": str(values_dir), "best_checkpoint": checkpoint.best_model_path or None,
            "last_checkpoint": str(run_dir / "checkpoints" / "last.ckpt"), "global_step": int(trainer.global_step),
            "fit": {k: float(v) for k, v in trainer.callback_metrics.items()}}


__all__ = ["PARAMS_FILE", "REPORT_FILE", "STAGES", "ego_model_digest", "load_ego_params", "policy_settings", "run_ego_model",
           "run_policy", "settings_from_config", "values_settings"]
