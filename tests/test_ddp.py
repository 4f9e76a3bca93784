"""``trainer=ddp`` on 2 CPU processes (gloo): Lightning re-runs train.py for rank 1, both ranks
train in lockstep on their halves of the windows, rank 0 alone writes the run dir.

Slow (two processes importing torch on a small machine): ``python -m pytest tests/test_ddp.py -m slow``.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
STEPS, BATCH = 3, 4  # data=tiny has batch_size 4


@pytest.mark.slow
def test_ddp_on_two_cpu_processes(tiny_dataset, tmp_path):
    run, hydra_dir = tmp_path / "run", tmp_path / "hydra"
    cmd = [sys.executable, "train.py", "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2",
           "trainer.precision=32-true", "trainer.num_threads=1",
           "data=tiny", f"data.data_dir={tiny_dataset}", "horizon=2s", f"run_dir={run}", f"hydra.run.dir={hydra_dir}",
           "callbacks.progress_bar=false", "trainer.max_epochs=1", f"trainer.limit_train_batches={STEPS}",
           "trainer.limit_val_batches=1", "trainer.limit_test_batches=2"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=540)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    # both processes joined the process group
    assert "GLOBAL_RANK: 0, MEMBER: 1/2" in out and "GLOBAL_RANK: 1, MEMBER: 2/2" in out
    assert (hydra_dir / "train_ddp_process_1.log").exists()  # rank 1 ran train.py in rank 0's Hydra dir
    # rank 0 wrote the checkpoints, one logger version and the timing of the global batch
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == STEPS  # optimizer steps, in lockstep on both ranks
    assert sorted(p.name for p in (run / "logs").iterdir()) == ["version_0"]
    assert (run / "logs" / "version_0" / "metrics.csv").stat().st_size > 0
    timing = json.loads((run / "timing.json").read_text())
    assert [(e["world_size"], e["samples"]) for e in timing] == [(2, 2 * STEPS * BATCH)]
    metrics = json.loads((run / "prediction_metrics.json").read_text())
    assert len(metrics["model"]["mse"]) == 4  # the test ran under DDP too (metrics summed over both ranks)
    summary, _ = json.JSONDecoder().raw_decode(r.stdout[r.stdout.index("{\n"):])  # (every rank prints one)
    assert summary["best_checkpoint"].startswith(str(run.resolve()))
