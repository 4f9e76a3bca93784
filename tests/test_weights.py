"""Shipped weights (observenet/weights): every shipped model loads and agrees with its card,
export -> load round-trips, names resolve wherever a checkpoint path is taken, and bad files
fail naming the file."""

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from conftest import assert_same_outputs, turning_memory
from observenet import weights
from observenet.model import ObserveNetModule
from observenet.model.system import read_checkpoint_hparams
from observenet.weights.__main__ import export, list_table, main as weights_main

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(grid_size_m=25.6, grid_resolution_m=0.8, horizon_s=2.0)  # 32 x 32 cells, K = 4


def test_the_default_model_ships():
    assert weights.DEFAULT_MODEL in weights.shipped()


@pytest.mark.parametrize("name", weights.observenet_models())
def test_every_shipped_model_loads_and_agrees_with_its_card(name):
    card = weights.read_card(name)
    pt, _ = weights.paths(name)
    assert pt.stat().st_size <= weights.MAX_WEIGHTS_BYTES
    module = ObserveNetModule.load(name)
    hp = card.raw["model"]
    assert module.hparams.horizon_s == hp["horizon_s"] == card.horizon_s
    assert module.k == hp["K"] == round(card.horizon_s / hp["frame_dt_s"])
    assert module.grid.cells == hp["grid"]["cells"]
    assert module.n_parameters == card.n_parameters
    assert all(v.dtype == torch.float32 for v in weights.read_state_dict(pt).values())
    for key in ("prediction_metrics", "train_wall_s", "data_digest", "commit"):
        assert card.raw.get(key) is not None, f"{name}.json lacks {key}"
    pm = card.prediction_metrics
    assert len(pm["steps_s"]) == len(pm["model_state_pos_err_m"]) == module.k
    if module.hparams.next_state_only:  # one branch, the next ego state: no grids to score
        assert module.k == 1 and "model" not in pm
        return
    for predictor in ("model", "copy_last", "const_vel"):
        assert len(pm[predictor]["mse"]) == len(pm[predictor]["dyn_iou"]) == module.k


@pytest.mark.parametrize("name", weights.observenet_models())
def test_a_shipped_model_predicts_the_documented_shapes(name):
    module = ObserveNetModule.load(name)
    cells = module.grid.cells
    memory, route = turning_memory(cells)
    grids, states = module.predict(memory, route)
    assert states.shape == (module.k, 4) and np.isfinite(states).all()
    if module.hparams.next_state_only:
        assert grids is None
        return
    assert grids.shape == (module.k, cells, cells) and grids.dtype == np.float32
    assert np.all((grids >= 0) & (grids <= 1))


def _windows(n=8, k=4, cells=32):
    """n single windows whose targets are the newest frame, a list: a map-style dataset for the
    DataLoader."""
    g = torch.Generator().manual_seed(0)
    items = []
    for _ in range(n):
        past = (torch.rand(5, cells, cells, generator=g) < 0.05).float()
        items.append({"past_grids": past, "route": torch.zeros(cells, cells),
                      "past_states": torch.randn(5, 4, generator=g),
                      "future_grids": past[-1:].expand(k, cells, cells).clone(),
                      "future_states": torch.randn(k, 4, generator=g),
                      "future_moving": torch.zeros(k, cells, cells)})
    return items


@pytest.fixture
def tmp_weights(tmp_path, monkeypatch):
    """An empty weights directory standing in for the package's."""
    d = tmp_path / "weights"
    d.mkdir()
    monkeypatch.setattr(weights, "WEIGHTS_DIR", d)
    return d


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A two-step Lightning run of a small module: <run>/checkpoints/model.ckpt, run_info.json and
    prediction_metrics.json as train() leaves them."""
    run_dir = tmp_path_factory.mktemp("run")
    torch.manual_seed(0)
    module = ObserveNetModule(**SMALL, motion_prior=False)
    trainer = L.Trainer(max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(run_dir))
    trainer.fit(module, DataLoader(_windows(), batch_size=4))
    (run_dir / "checkpoints").mkdir()
    ckpt = run_dir / "checkpoints" / "model.ckpt"
    trainer.save_checkpoint(ckpt)
    steps = [0.5, 1.0, 1.5, 2.0]
    metrics = {"steps_s": steps, **{p: {"mse": [0.01] * 4, "dyn_iou": [0.02] * 4} for p in
                                     ("model", "copy_last", "const_vel")}}
    (run_dir / "prediction_metrics.json").write_text(json.dumps(metrics))
    (run_dir / "run_info.json").write_text(json.dumps({"command": "python train.py data=tiny", "commit": "abc123",
                                                       "data_digest": "0123456789ab", "train_wall_s": 12.5,
                                                       "cpu": "test CPU, 2 cores"}))
    return ckpt, module


def test_export_then_load_round_trips_to_identical_logits(run, tmp_weights):
    ckpt, trained = run
    pt, card_path = export(ckpt, "tiny2s", out_dir=tmp_weights)
    card = json.loads(card_path.read_text())
    assert card["data_digest"] == "0123456789ab" and card["commit"] == "abc123" and card["train_wall_s"] == 12.5
    assert card["training"]["steps"] == 2 and card["model"]["K"] == 4 and card["model"]["grid"]["cells"] == 32
    assert weights.shipped() == ["tiny2s"]
    loaded = ObserveNetModule.load("tiny2s")
    assert loaded.hparams.horizon_s == 2.0 and read_checkpoint_hparams("tiny2s")["horizon_s"] == 2.0
    b = _windows(n=2)
    x = {k: torch.stack([it[k] for it in b]) for k in b[0]}
    assert_same_outputs(trained, loaded, x["past_grids"], x["route"], x["past_states"])
    assert "tiny2s" in list_table() and "2 s" in list_table()


def test_an_lbc_checkpoint_exports_with_its_waypoint_errors_and_loads_by_name(run, tmp_weights, tmp_path):
    import lightning as L

    from observenet.lbc.system import LBCModule

    run_dir = tmp_path / "lbc_run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "logs" / "version_0").mkdir(parents=True)
    (run_dir / "logs" / "version_0" / "metrics.csv").write_text(
        "epoch,step,test/expert_err_m,test/straight_err_m,val/loss\n0,10,,,0.9\n0,10,0.81,0.52,\n")
    (run_dir / "run_info.json").write_text(json.dumps({"command": "python -m observenet.lbc.train", "commit": "abc",
                                                       "data_digest": "ccde223a5366", "train_wall_s": 60.0}))
    torch.manual_seed(0)
    teacher = LBCModule(role="teacher", grid_size_m=25.6)
    ckpt = run_dir / "checkpoints" / "best.ckpt"
    torch.save({"state_dict": teacher.state_dict(), "hyper_parameters": dict(teacher.hparams),
                "pytorch-lightning_version": L.__version__, "epoch": 2, "global_step": 30}, ckpt)
    _, card_path = export(ckpt, "lbc_teacher", out_dir=tmp_weights)
    card = json.loads(card_path.read_text())
    assert card["system"] == "lbc" and card["waypoint_metrics"] == {"test/expert_err_m": 0.81, "test/straight_err_m": 0.52}
    assert card["training"]["epochs"] == 3 and card["data_digest"] == "ccde223a5366"
    assert weights.observenet_models() == [] and weights.read_card("lbc_teacher").horizon_s == 2.5
    loaded = LBCModule.load("lbc_teacher")
    image, speed = torch.rand(2, 5, 32, 32), torch.tensor([3.0, 8.0])
    teacher.eval()
    with torch.no_grad():
        assert torch.equal(loaded(image, speed), teacher(image, speed))
    assert "| lbc_teacher | 2.5 s |" in list_table()
    export(run[0], "tiny2s", out_dir=tmp_weights)
    assert weights.observenet_models() == ["tiny2s"]
    with pytest.raises(ValueError, match="the shipped model tiny2s is not an LBC model"):
        LBCModule.load("tiny2s")


def test_export_refuses_to_overwrite_without_force(run, tmp_weights, capsys):
    ckpt, _ = run
    export(ckpt, "m", out_dir=tmp_weights)
    before = (tmp_weights / "m.pt").read_bytes()
    assert weights_main(["export", str(ckpt), "--name", "m", "--out-dir", str(tmp_weights)]) == 2
    assert "--force" in capsys.readouterr().err
    assert weights_main(["export", str(ckpt), "--name", "m", "--out-dir", str(tmp_weights), "--force"]) == 0
    assert (tmp_weights / "m.pt").read_bytes() == before


def test_bad_names_and_files_fail_naming_the_file(run, tmp_weights):
    ckpt, _ = run
    export(ckpt, "good", out_dir=tmp_weights)
    with pytest.raises(weights.WeightsError, match=r"no shipped model named 'nope'.*shipped: good"):
        ObserveNetModule.load("nope")
    # a card whose tensors do not match: another horizon than the weights were trained for
    shutil.copy(tmp_weights / "good.pt", tmp_weights / "wrongk.pt")
    card = json.loads((tmp_weights / "good.json").read_text())
    card["hparams"]["horizon_s"] = 5.0
    (tmp_weights / "wrongk.json").write_text(json.dumps(card))
    with pytest.raises(weights.WeightsError, match=r"wrongk.pt do not match their card wrongk.json"):
        ObserveNetModule.load("wrongk")
    # a corrupt .pt
    (tmp_weights / "broken.pt").write_bytes((tmp_weights / "good.pt").read_bytes()[:500])
    shutil.copy(tmp_weights / "good.json", tmp_weights / "broken.json")
    with pytest.raises(weights.WeightsError, match=r"broken.pt cannot be read"):
        ObserveNetModule.load("broken")
    # a card that lies about the parameter count
    card = json.loads((tmp_weights / "good.json").read_text())
    card["n_parameters"] += 1
    shutil.copy(tmp_weights / "good.pt", tmp_weights / "count.pt")
    (tmp_weights / "count.json").write_text(json.dumps(card))
    with pytest.raises(weights.WeightsError, match=r"count.json says \d+ parameters"):
        ObserveNetModule.load("count")
    assert weights_main(["list"]) == 0


def test_export_names_the_on_policy_data_and_the_shipped_model_it_started_from(run, tmp_weights, tmp_path):
    """A DAgger round's card says, without hand edits, which command generated each on-policy
    dataset, how many episodes it holds, and which shipped model drove it and was fine-tuned."""
    ckpt, _ = run
    export(ckpt, "round0", out_dir=tmp_weights)  # its card's training.checkpoint is ckpt
    data = tmp_path / "onpolicy"
    data.mkdir()
    (data / "spec.json").write_text(json.dumps({"spec_digest": "c277086b102c", "driver": "observenet",
                                                "ckpt": str(ckpt), "seed": 1}))
    (data / "meta.json").write_text(json.dumps({"n_episodes": 37, "n_samples": 12000}))
    (data / "run_info.json").write_text(json.dumps({"command": "python -m observenet.data.generate seed=1",
                                                    "commit": "ffd0567"}))
    run_dir = tmp_path / "round1"
    shutil.copytree(Path(ckpt).parent.parent, run_dir)
    info = json.loads((run_dir / "run_info.json").read_text())
    info["on_policy_data"] = [{"data_dir": str(data), "digest": "c277086b102c"},
                              {"data_dir": str(tmp_path / "gone"), "digest": "3d8929d8e871"}]
    info["init_from"] = {"source": str(ckpt), "loaded": 25, "fresh": []}
    (run_dir / "run_info.json").write_text(json.dumps(info))
    _, card_path = export(run_dir / "checkpoints" / "model.ckpt", "round1", out_dir=tmp_weights)
    card = json.loads(card_path.read_text())
    first, gone = card["on_policy_data"]
    assert first == {"data_dir": str(data), "digest": "c277086b102c", "command": "python -m observenet.data.generate seed=1",
                     "commit": "ffd0567", "driver": "observenet", "ckpt": str(ckpt), "driven_by": "round0",
                     "seed": 1, "episodes": 37}
    assert gone == {"data_dir": str(tmp_path / "gone"), "digest": "3d8929d8e871"}  # no directory: as recorded
    assert card["training"]["init_from"]["shipped_as"] == "round0"


def test_screen_records_from_a_committed_csv_or_an_eval_dir_with_its_commit(run, tmp_weights, tmp_path, capsys):
    ckpt, _ = run
    export(ckpt, "scr", out_dir=tmp_weights)
    csv_path = tmp_path / "ev" / "episodes.csv"
    csv_path.parent.mkdir()
    lines = ["scenario,seed,driver,completion_pct,tick_ms_p95,end_reason",
             "overtake,0,observenet,40.0,50.0,collision", "overtake,1,observenet,100.0,70.0,route_completed",
             "opposite,0,observenet,20.0,,timeout", "opposite,0,dwa,100.0,10.0,route_completed"]
    csv_path.write_text("\n".join(lines) + "\n")
    assert weights_main(["screen", "scr", str(csv_path), "--commit", "abc1234"]) == 0
    screen = json.loads((tmp_weights / "scr.json").read_text())["screen"]
    assert screen["commit"] == "abc1234" and screen["source"] == str(csv_path.resolve())
    assert screen["scenarios"]["overtake"] == {"episodes": 2, "seeds": [0, 1], "collided": 1, "timeout": 0,
                                               "completion_pct_mean": 70.0, "tick_ms_p95_max": 70.0}
    assert screen["scenarios"]["opposite"]["timeout"] == 1 and screen["scenarios"]["opposite"]["tick_ms_p95_max"] is None
    # an evaluation's directory: the commit is the one its run_info.json records, shortened
    (csv_path.parent / "run_info.json").write_text(json.dumps({"commit": "ad394b8f00d" + "0" * 29}))
    assert weights_main(["screen", "scr", str(csv_path.parent), "--driver", "dwa"]) == 0
    screen = json.loads((tmp_weights / "scr.json").read_text())["screen"]
    assert screen["commit"] == "ad394b8" and screen["driver"] == "dwa" and list(screen["scenarios"]) == ["opposite"]
    assert weights_main(["screen", "scr", str(csv_path), "--driver", "lbc"]) == 2
    assert "holds no episode of driver 'lbc'" in capsys.readouterr().err


def test_init_from_loads_matching_tensors_and_leaves_the_rest_fresh(run, tmp_weights):
    ckpt, trained = run
    export(ckpt, "src", out_dir=tmp_weights)
    longer = ObserveNetModule(**{**SMALL, "horizon_s": 3.0}, motion_prior=False)  # K = 6: branches differ
    before = {k: v.clone() for k, v in longer.state_dict().items()}
    report = weights.init_from(longer, "src")
    assert report["loaded"] and report["fresh"]
    src = trained.state_dict()
    for k in report["loaded"]:
        assert torch.equal(longer.state_dict()[k], src[k])
    for k in report["fresh"]:
        assert torch.equal(longer.state_dict()[k], before[k])
        assert k not in src or src[k].shape != before[k].shape
    # a Lightning checkpoint path works too, and gives the same split
    assert weights.init_from(ObserveNetModule(**{**SMALL, "horizon_s": 3.0}, motion_prior=False),
                             ckpt)["loaded"] == report["loaded"]


@pytest.mark.slow
def test_package_data_installs_with_a_non_editable_build(tmp_path):
    """`pip install .` ships the weights: the wheel a non-editable install builds holds them."""
    names = weights.shipped()
    if not names:
        pytest.fail("no shipped model to look for in the wheel")
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".venv", "outputs", "multirun", ".git", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", "build"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, timeout=300)
    wheel = next((tmp_path / "dist").glob("*.whl"))
    inside = set(zipfile.ZipFile(wheel).namelist())
    for name in names:
        assert f"observenet/weights/{name}.pt" in inside and f"observenet/weights/{name}.json" in inside


def test_the_dataset_cache_lives_under_observenet_cache(monkeypatch, tmp_path):
    from observenet.data.generate import cache_root, default_out_dir
    from observenet.training import _generation_spec
    from conftest import as_dict, compose_train

    spec = _generation_spec(as_dict(compose_train([]))["data"])
    monkeypatch.setenv("OBSERVENET_CACHE", str(tmp_path / "c"))
    assert default_out_dir(spec) == tmp_path / "c" / "datasets" / spec.digest()
    monkeypatch.delenv("OBSERVENET_CACHE")
    assert cache_root() == Path.home() / ".cache" / "observenet"
    # data.data_dir still wins
    from observenet.data.datamodule import ObserveNetDataModule
    assert ObserveNetDataModule(spec=spec, data_dir=str(tmp_path / "mine")).data_dir == tmp_path / "mine"


def test_precision_auto_takes_bf16_only_where_the_cpu_has_it(monkeypatch):
    from observenet import precision

    monkeypatch.setattr(precision, "native_bf16_cpu", lambda: True)
    assert precision.training_precision("auto", "cpu") == "bf16-mixed"
    assert precision.training_precision("auto", "gpu") == "32-true"  # accelerator configs name their own
    monkeypatch.setattr(precision, "native_bf16_cpu", lambda: False)
    assert precision.training_precision("auto", "cpu") == "32-true"
    assert precision.training_precision("16-mixed", "gpu") == "16-mixed"


@pytest.mark.slow
def test_evaluate_without_ckpt_drives_the_default_shipped_model(tmp_path):
    """`python -m observenet.evaluate drivers=[observenet]` needs no checkpoint: it says which shipped
    model it uses and drives a short episode with it."""
    out = tmp_path / "ev"
    proc = subprocess.run([sys.executable, "-m", "observenet.evaluate", "drivers=[observenet]", "scenario=overtake",
                           "seeds=1", "max_ticks=30", f"out_dir={out}"], cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"use the shipped model {weights.DEFAULT_MODEL}" in proc.stderr
    import csv
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == 1 and rows[0]["driver"] == "observenet" and rows[0]["error"] == ""
    assert rows[0]["end_reason"] in ("truncated", "collision")
