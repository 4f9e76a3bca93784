"""``train_lbc(cfg)``: one training of LBC's teacher or student, behind ``python -m observenet.lbc.train``.

The windows are ObserveNet's (``ObserveNetDataModule``), ``lbc.waypoints`` future frames long, so
their future ego states are the expert's waypoints; the teacher's windows carry the privileged
view (a format-2 dataset). Checkpoints, the run dir, resuming with ``ckpt_path=last`` and the
run's ``run_info.json`` are those of ``observenet.training``. Returns the fit's and the test
split's logged metrics.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch

from ..config import LBCTrainConfig, check_grid, check_keys, check_on_policy, check_trainer
from ..errors import is_number, need
from ..provenance import RunInfo
from ..training import Throughput, _container, _data_digest, _generation_spec, _resolve_ckpt, run_checkpoints
from .system import ROLES, SUPERVISIONS, LBCModule


def check_lbc_config(c: dict) -> None:
    """Keys, grid, trainer and the LBC settings of a composed ``LBCTrainConfig``."""
    check_keys(c, LBCTrainConfig)
    check_grid(c["data"]["grid"], "data.grid")
    check_trainer(c["trainer"])
    m = c["lbc"]
    need(m["role"] in ROLES, "lbc.role", m["role"], f"choose from {', '.join(ROLES)}")
    need(m["supervision"] in SUPERVISIONS, "lbc.supervision", m["supervision"], f"choose from {', '.join(SUPERVISIONS)}")
    need(m["role"] == "student" or m["supervision"] == "expert", "lbc.supervision", m["supervision"],
         "the teacher learns from the expert (lbc.supervision=expert)")
    need(m["supervision"] != "teacher" or bool(m["teacher"]), "lbc.teacher", m["teacher"],
         "lbc.supervision=teacher needs the teacher's checkpoint: lbc.teacher=<path>")
    need(isinstance(m["waypoints"], int) and m["waypoints"] >= 1, "lbc.waypoints", m["waypoints"], "an integer >= 1")
    need(is_number(m["lr"]) and m["lr"] > 0, "lbc.lr", m["lr"], "must be > 0")
    need(len(m["channels"]) >= 2, "lbc.channels", m["channels"], "at least two encoder stages")
    for key in ("max_shift_m", "max_rotation_deg"):
        need(is_number(m[key]) and m[key] >= 0, f"lbc.{key}", m[key], "must be >= 0")
    need(m["prior_sigma_m"] is None or (is_number(m["prior_sigma_m"]) and m["prior_sigma_m"] > 0), "lbc.prior_sigma_m",
         m["prior_sigma_m"], "must be > 0 m, or null (no straight-on prior)")
    need(c["tau_i"] >= 3, "tau_i", c["tau_i"], "must be >= 3 (the teacher's view reaches 1 s back)")
    d = c["data"]
    need(not d["on_policy_data"] or m["supervision"] == "teacher", "data.on_policy_data", d["on_policy_data"],
         "on-policy episodes have no expert labels: the teacher labels them (lbc.supervision=teacher)")
    check_on_policy(d)


def train_lbc(cfg, run_dir: str | Path | None = None) -> dict[str, Any]:
    c = _container(cfg)
    check_lbc_config(c)
    run_dir = Path(run_dir or c.get("run_dir") or "outputs/lbc/manual")
    d, m, t = c["data"], c["lbc"], c["trainer"]
    L.seed_everything(c["seed"], workers=True, verbose=False)
    if t.get("num_threads"):
        torch.set_num_threads(int(t["num_threads"]))
    from ..data.datamodule import ObserveNetDataModule
    from ..perception import GridSpec

    grid = GridSpec(**d["grid"])
    module = LBCModule(role=m["role"], supervision=m["supervision"], waypoints=m["waypoints"],
                       frame_dt_s=c["frame_dt_s"], tau_i=c["tau_i"], grid_size_m=grid.size_m,
                       grid_resolution_m=grid.resolution_m, channels=tuple(m["channels"]), lr=m["lr"],
                       max_shift_m=m["max_shift_m"], max_rotation_deg=m["max_rotation_deg"],
                       prior_sigma_m=m["prior_sigma_m"], prior_sigma_grows=m["prior_sigma_grows"])
    if m["init_from"] and c["ckpt_path"] is None:
        module.net.load_state_dict(LBCModule.load(m["init_from"]).net.state_dict())
        print(f"lbc: weights from {m['init_from']}", file=sys.stderr)
    if m["supervision"] == "teacher":
        module.set_teacher(LBCModule.load(m["teacher"]))
    privileged = m["role"] == "teacher" or m["supervision"] == "teacher"
    datamodule = ObserveNetDataModule(
        spec=_generation_spec(d), data_dir=d["data_dir"], tau_i=c["tau_i"],
        horizon_s=m["waypoints"] * c["frame_dt_s"], frame_dt_s=c["frame_dt_s"], batch_size=d["batch_size"],
        num_workers=d["num_workers"], pin_memory=d["pin_memory"], split_seed=d["split_seed"],
        generate_workers=d["generate_workers"], eval_window_stride=d["eval_window_stride"],
        precompute_windows=d["precompute_windows"], with_privileged=privileged,
        extra_data_dirs=tuple(d["on_policy_data"]), drop_before_collision_s=d["drop_before_collision_s"])
    ckpt_dir = run_dir / "checkpoints"
    checkpoint, rolling = run_checkpoints(run_dir, c["callbacks"]["checkpoint"])
    from lightning.pytorch.loggers import CSVLogger

    from ..precision import training_precision
    trainer = L.Trainer(
        default_root_dir=str(run_dir), max_epochs=t["max_epochs"], accelerator=t["accelerator"],
        devices=t["devices"], strategy=t["strategy"], num_nodes=t["num_nodes"],
        precision=training_precision(str(t["precision"]), str(t["accelerator"])),
        limit_train_batches=t["limit_train_batches"], limit_val_batches=t["limit_val_batches"],
        limit_test_batches=t["limit_test_batches"], val_check_interval=t["val_check_interval"],
        log_every_n_steps=t["log_every_n_steps"], gradient_clip_val=t["gradient_clip_val"],
        fast_dev_run=t["fast_dev_run"], deterministic=t["deterministic"],
        callbacks=[checkpoint, rolling, Throughput(run_dir)], logger=CSVLogger(save_dir=str(run_dir), name="logs"),
        enable_progress_bar=c["callbacks"]["progress_bar"], **t.get("extra", {}))
    datamodule.prepare_data()
    info = RunInfo(run_dir)
    info.start(data_digest=_data_digest(datamodule), lbc_role=m["role"], lbc_supervision=m["supervision"])
    t0 = time.perf_counter()
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=_resolve_ckpt(c["ckpt_path"], ckpt_dir))
    finally:
        info.add_fit_wall(time.perf_counter() - t0)
    fit = {k: float(v) for k, v in trainer.callback_metrics.items()}
    best = checkpoint.best_model_path or None
    if best and not t["fast_dev_run"]:
        module = LBCModule.load(best)
        if m["supervision"] == "teacher":
            module.set_teacher(LBCModule.load(m["teacher"]))
    out = trainer.test(module, datamodule=datamodule, verbose=False)
    return {"run_dir": str(run_dir), "best_checkpoint": best, "fit": fit,
            "test": {k: float(v) for k, v in (out[0] if out else {}).items()}}


__all__ = ["check_lbc_config", "train_lbc"]
