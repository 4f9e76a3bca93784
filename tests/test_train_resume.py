"""Interrupted work loses nothing: a SIGKILLed ``python train.py`` resumes with ``ckpt_path=last``
from its newest step checkpoint, keeps every earlier log row and checkpoint, and a moved run dir
resumes too (checkpoint state names its files relative to the run dir)."""

import csv
import os
import signal
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from observenet.training import RunDirCheckpoint, train

from conftest import tiny_cfg

ROOT = Path(__file__).resolve().parents[1]
STEPS_PER_EPOCH, EPOCHS = 4, 2
SHORT = [f"trainer.max_epochs={EPOCHS}", f"trainer.limit_train_batches={STEPS_PER_EPOCH}",
         "trainer.limit_val_batches=1", "trainer.log_every_n_steps=1", "run_test=false"]


def _train_py(data_dir, run_dir, hydra_dir, *extra):
    return [sys.executable, "train.py", "data=tiny", f"data.data_dir={data_dir}", "horizon=2s", f"run_dir={run_dir}",
            f"hydra.run.dir={hydra_dir}", "callbacks.progress_bar=false", *SHORT, *extra]


def _step(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=False)["global_step"])


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _train_steps(path: Path) -> list[int]:
    return [int(r["step"]) for r in _rows(path) if r.get("train/loss")]


def _val_loss_by_epoch(*paths: Path) -> dict[int, float]:
    return {int(r["epoch"]): float(r["val/loss"]) for p in paths for r in _rows(p) if r.get("val/loss")}


@pytest.mark.slow
def test_killed_run_resumes_from_its_step_checkpoint_and_keeps_every_log_row(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    ck = run / "checkpoints"
    # a step checkpoint after every step; every best checkpoint kept, so none may go missing
    extra = ["callbacks.checkpoint.every_n_train_steps=1", "callbacks.checkpoint.save_top_k=-1"]
    proc = subprocess.Popen(_train_py(tiny_dataset, run, tmp_path / "hydra1", *extra), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    try:
        # kill in the middle of epoch 1: rolling.ckpt written after epoch 0's last.ckpt
        while proc.poll() is None and time.monotonic() < deadline:
            last, rolling = ck / "last.ckpt", ck / "rolling.ckpt"
            if last.exists() and rolling.exists() and rolling.stat().st_mtime_ns > last.stat().st_mtime_ns:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and time.monotonic() >= deadline:
            proc.kill()
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"train.py ended before it could be killed:\n{err[-3000:]}"

    saved = max(_step(ck / "last.ckpt"), _step(ck / "rolling.ckpt"))
    assert STEPS_PER_EPOCH < saved < EPOCHS * STEPS_PER_EPOCH  # killed mid-epoch 1, after a step checkpoint
    kept_ckpts = sorted(p.name for p in ck.glob("*.ckpt"))
    assert any(n.startswith("best-epoch000") for n in kept_ckpts)
    v0 = run / "logs" / "version_0" / "metrics.csv"
    v0_text = v0.read_text()
    # the rows the checkpoint covers were flushed before the kill (the CSV logger alone buffers 100 steps).
    # Lightning writes a step checkpoint (global step N) in on_train_batch_end and logs that batch's
    # row (step N - 1) just after it, so a kill inside that gap of milliseconds loses that one row
    v0_steps = set(_train_steps(v0))
    assert set(range(saved - 1)) <= v0_steps <= set(range(saved + 1))

    r = subprocess.run(_train_py(tiny_dataset, run, tmp_path / "hydra2", *extra, "ckpt_path=last"), cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"global step {saved})" in r.stderr  # train: resuming from ... (epoch 1, global step N)

    # resumed at the saved step, not at 0, and ended at max_epochs x limit_train_batches
    v1 = run / "logs" / "version_1" / "metrics.csv"
    assert _train_steps(v1) == list(range(saved, EPOCHS * STEPS_PER_EPOCH))
    lost = set(range(EPOCHS * STEPS_PER_EPOCH)) - v0_steps - set(_train_steps(v1))
    assert lost <= {saved - 1}, lost
    assert _step(ck / "last.ckpt") == EPOCHS * STEPS_PER_EPOCH
    # the killed run's log is untouched (the resumed one went to version_1) and no checkpoint is lost
    assert v0.read_text() == v0_text
    assert set(kept_ckpts) <= {p.name for p in ck.glob("*.ckpt")}
    assert any(p.name.startswith("best-epoch001") for p in ck.glob("*.ckpt"))
    # timing.json keeps epoch 0 (from the killed run) and adds the resumed epoch 1
    import json
    assert [e["epoch"] for e in json.loads((run / "timing.json").read_text())] == [0, 1]


def test_moved_run_dir_resumes_into_the_new_place(tiny_dataset, tmp_path):
    a, b = tmp_path / "A", tmp_path / "B"
    short = ["trainer.limit_train_batches=2", "trainer.limit_val_batches=1", "run_test=false"]
    train(tiny_cfg(tiny_dataset, a, "trainer.max_epochs=1", *short))
    shutil.move(a, b)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = train(tiny_cfg(tiny_dataset, b, "trainer.max_epochs=2", "ckpt_path=last", *short))
    assert not [w for w in caught if "dirpath has changed" in str(w.message)]
    assert not a.exists()  # nothing written to the old place
    assert [e["epoch"] for e in result["timing"]] == [1]  # resumed, not restarted

    # best-model tracking survived the move: one best checkpoint (save_top_k=1), the better epoch's, in B
    ck = b.resolve() / "checkpoints"
    best = sorted(ck.glob("best-*.ckpt"))
    val = _val_loss_by_epoch(b / "logs" / "version_0" / "metrics.csv", b / "logs" / "version_1" / "metrics.csv")
    assert sorted(val) == [0, 1]
    assert [p.name[:len("best-epoch000")] for p in best] == [f"best-epoch{min(val, key=val.get):03d}"]
    assert Path(result["best_checkpoint"]) == best[0]

    # the saved checkpoint state holds no absolute path: the run dir can move again
    states = torch.load(ck / "last.ckpt", map_location="cpu", weights_only=False)["callbacks"]
    paths = [v for s in states.values() for k, v in s.items() if k.endswith("path") and v]
    paths += [p for s in states.values() for p in s.get("best_k_models", {})]
    assert paths and all(not os.path.isabs(p) for p in paths), paths


def _filled(cb: ModelCheckpoint, run: Path) -> ModelCheckpoint:
    d = str(run.resolve() / "checkpoints")
    cb.best_model_path = cb.kth_best_model_path = f"{d}/best-epoch001.ckpt"
    cb.last_model_path = f"{d}/last.ckpt"
    cb.best_k_models = {f"{d}/best-epoch001.ckpt": torch.tensor(0.25), f"{d}/best-epoch000.ckpt": torch.tensor(0.5)}
    cb.best_model_score = torch.tensor(0.25)
    cb.kth_value = torch.tensor(0.5)
    return cb


def _moved(a: Path, b: Path) -> None:
    (a / "checkpoints").mkdir(parents=True)
    for name in ("best-epoch000.ckpt", "best-epoch001.ckpt", "last.ckpt"):
        (a / "checkpoints" / name).write_bytes(b"")
    shutil.move(a, b)


def _loaded_into_b(state: dict, b: Path) -> RunDirCheckpoint:
    cb = RunDirCheckpoint(b, dirpath=b / "checkpoints", monitor="val/loss", save_top_k=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Lightning warns when it drops the tracking of a moved dirpath
        cb.load_state_dict(state)
    return cb


def test_checkpoint_state_moves_with_the_run_dir(tmp_path):
    a, b = tmp_path / "A", tmp_path / "B"
    src = _filled(RunDirCheckpoint(a, dirpath=a / "checkpoints", monitor="val/loss", save_top_k=2), a)
    state = src.state_dict()
    assert state["best_model_path"] == os.path.join("checkpoints", "best-epoch001.ckpt")
    assert state["dirpath"] == "checkpoints"
    _moved(a, b)
    cb = _loaded_into_b(state, b)
    bdir = str(b.resolve() / "checkpoints")
    assert cb.best_model_path == cb.kth_best_model_path == f"{bdir}/best-epoch001.ckpt"
    assert cb.last_model_path == f"{bdir}/last.ckpt"
    assert sorted(cb.best_k_models) == [f"{bdir}/best-epoch000.ckpt", f"{bdir}/best-epoch001.ckpt"]
    assert float(cb.best_model_score) == 0.25 and float(cb.kth_value) == 0.5


def test_absolute_state_of_a_plain_model_checkpoint_is_rebased(tmp_path):
    """Checkpoints written before RunDirCheckpoint (absolute paths, ModelCheckpoint's state key)."""
    a, b = tmp_path / "A", tmp_path / "B"
    plain = _filled(ModelCheckpoint(dirpath=a / "checkpoints", monitor="val/loss", save_top_k=2), a)
    _moved(a, b)
    cb = _loaded_into_b(plain.state_dict(), b)
    assert cb.state_key == plain.state_key  # Lightning finds the old state under the same key
    bdir = str(b.resolve() / "checkpoints")
    assert cb.best_model_path == f"{bdir}/best-epoch001.ckpt"
    assert sorted(cb.best_k_models) == [f"{bdir}/best-epoch000.ckpt", f"{bdir}/best-epoch001.ckpt"]
    assert float(cb.best_model_score) == 0.25


def test_state_of_another_runs_checkpoint_starts_tracking_afresh(tmp_path):
    """ckpt_path=<another run>/checkpoints/last.ckpt into a new run dir: its best files are not there."""
    a, c = tmp_path / "A", tmp_path / "C"
    state = _filled(RunDirCheckpoint(a, dirpath=a / "checkpoints", monitor="val/loss", save_top_k=2), a).state_dict()
    cb = RunDirCheckpoint(c, dirpath=c / "checkpoints", monitor="val/loss", save_top_k=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cb.load_state_dict(state)
    assert any("starts afresh" in str(w.message) for w in caught)
    assert cb.best_model_path == "" and cb.best_model_score is None and cb.best_k_models == {}


def test_same_config_and_seed_give_the_same_training_curve_on_cpu(tiny_dataset, tmp_path):
    runs = []
    for name in ("a", "b"):
        train(tiny_cfg(tiny_dataset, tmp_path / name, "trainer.max_epochs=2", "trainer.limit_train_batches=3",
                       "trainer.limit_val_batches=2", "run_test=false", "trainer.log_every_n_steps=1"))
        rows = _rows(tmp_path / name / "logs" / "version_0" / "metrics.csv")
        curve = [(r["step"], r.get("train/loss"), r.get("val/loss")) for r in rows
                 if r.get("train/loss") or r.get("val/loss")]
        weights = torch.load(tmp_path / name / "checkpoints" / "last.ckpt", map_location="cpu",
                             weights_only=False)["state_dict"]
        runs.append((curve, weights))
    (curve_a, w_a), (curve_b, w_b) = runs
    assert len(curve_a) >= 6 and curve_a == curve_b  # every logged loss, to the printed digit
    assert w_a.keys() == w_b.keys() and all(torch.equal(w_a[k], w_b[k]) for k in w_a)
    assert any(a[1] != curve_a[0][1] for a in curve_a[1:] if a[1])  # it did train
