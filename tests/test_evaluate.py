"""The closed-loop evaluation end to end on short episodes: every report file, resuming, recorded
failures, worker processes, the command line and its errors, the training callback and a
two-run local multirun with its summary."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from observenet.cores import limit_threads, threads_per_worker
from observenet.eval import closed_loop
from observenet.eval.closed_loop import EvalConfigError, EvalSpec, evaluate
from observenet.model import ObserveNetModule
from observenet.training import train

from conftest import tiny_cfg

ROOT = Path(__file__).resolve().parents[1]


def read_rows(out: Path) -> list[dict]:
    with (out / "episodes.csv").open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_two_episode_evaluation_writes_every_report_file(tmp_path):
    spec = EvalSpec(scenarios=("overtake",), drivers=("dwa", "observenet"), seeds=1, out_dir=str(tmp_path),
                    module=ObserveNetModule(horizon_s=2.0), video=True, max_ticks=30)
    result = evaluate(spec, progress=False)
    rows = read_rows(tmp_path)
    assert [(r["scenario"], r["seed"], r["driver"]) for r in rows] == [("overtake", "0", "dwa"),
                                                                       ("overtake", "0", "observenet")]
    for r in rows:
        assert r["error"] == "" and r["end_reason"] == "truncated", r
        assert 0.0 <= float(r["e_ct_m"]) < 3.0 and int(r["collisions"]) == 0
        assert 0.0 < float(r["completion_pct"]) < 100.0  # 3 s of a 270 m route
        assert float(r["tick_ms_median"]) > 0
        npz = np.load(tmp_path / "series" / f"overtake_{r['driver']}_seed000.npz")
        assert npz["e_ct"].shape == (30,) and npz["ego"].shape == (30, 5)
        cap = cv2.VideoCapture(str(tmp_path / r["video"]))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
        cap.release()
    for name in ("results.csv", "results.md", "fig8_overtake.png", "trajectories_overtake.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "results.md").read_text()
    assert "overtake" in md and "dwa" in md and "observenet" in md
    assert {(r["scenario"], r["driver"]) for r in result["results"]} == {("overtake", "dwa"), ("overtake", "observenet")}
    # a re-run of the same evaluation finds every episode done
    assert evaluate(spec, progress=False)["rows"] == []


@pytest.mark.slow
def test_an_interrupted_evaluation_runs_only_the_missing_episodes(tmp_path):
    spec = EvalSpec(scenarios=("overtake",), drivers=("dwa",), seeds=1, out_dir=str(tmp_path), max_ticks=10)
    evaluate(spec, progress=False)
    with (tmp_path / "episodes.csv").open("a") as f:
        f.write("overtake,1,dw")  # the torn last line of a killed run
    more = evaluate(EvalSpec(**{**spec.__dict__, "seeds": 3}), progress=False)
    assert [(r["seed"], r["driver"]) for r in more["rows"]] == [(1, "dwa"), (2, "dwa")]
    done = {(r["seed"], r["driver"]) for r in read_rows(tmp_path)}
    assert {("0", "dwa"), ("1", "dwa"), ("2", "dwa")} <= done


def test_a_failing_episode_is_recorded_and_the_rest_runs(tmp_path, monkeypatch):
    real = closed_loop.make_driver

    def flaky(name, module=None, **kw):
        driver = real(name, module, **kw)
        if name == "dwa":
            act, n = driver.act, [0]

            def broken(obs):
                n[0] += 1
                if n[0] == 5:
                    raise RuntimeError("solver exploded")
                return act(obs)
            driver.act = broken
        return driver

    monkeypatch.setattr(closed_loop, "make_driver", flaky)
    evaluate(EvalSpec(scenarios=("overtake",), drivers=("dwa", "reference"), seeds=1, out_dir=str(tmp_path),
                      max_ticks=20), progress=False)
    rows = {r["driver"]: r for r in read_rows(tmp_path)}
    assert rows["dwa"]["end_reason"] == "error" and "solver exploded" in rows["dwa"]["error"]
    assert (tmp_path / "overtake_dwa_seed000.error.txt").exists()
    assert rows["reference"]["error"] == "" and rows["reference"]["end_reason"] == "truncated"
    assert "reference" in (tmp_path / "results.md").read_text()


@pytest.mark.slow
def test_the_same_seed_gives_the_same_metrics(tmp_path):
    def once(d):
        evaluate(EvalSpec(scenarios=("side_cutoff_left",), drivers=("dwa",), seeds=1, out_dir=str(d),
                          max_ticks=40), progress=False)
        row = read_rows(d)[0]
        return {k: v for k, v in row.items() if not k.startswith("tick_ms") and k not in ("wall_s", "rss_mb")}
    assert once(tmp_path / "a") == once(tmp_path / "b")


@pytest.mark.slow
def test_episodes_run_in_worker_processes(tmp_path):
    out = evaluate(EvalSpec(scenarios=("opposite",), drivers=("dwa", "oracle"), seeds=1, out_dir=str(tmp_path),
                            workers=2, max_ticks=15), progress=False)
    assert sorted(r["driver"] for r in out["rows"]) == ["dwa", "oracle"]
    assert all(r.get("error", "") == "" for r in out["rows"])


def test_worker_processes_share_the_cores_between_them():
    assert [threads_per_worker(w, 16) for w in (1, 2, 3, 16, 32)] == [16, 8, 5, 1, 1]
    assert threads_per_worker(2, 2) == 1
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    import torch

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=limit_threads,
                             initargs=(3,)) as pool:
        assert pool.submit(torch.get_num_threads).result() == 3
        assert pool.submit(cv2.getNumThreads).result() == 3


@pytest.mark.parametrize("kw,key", [
    ({"drivers": ("dwa", "nope")}, "drivers"),
    ({"drivers": ("observenet",), "ckpt": "no_such_model"}, "ckpt"),
    ({"drivers": ("observenet",), "ckpt": "/no/such.ckpt"}, "ckpt"),
    ({"scenarios": ("nowhere",)}, "scenario"),
    ({"seeds": 0}, "seeds"),
    ({"workers": 0}, "workers"),
    ({"predict_precision": "fp16"}, "predict_precision"),
    ({"predict_prior_flow": "lucas_kanade"}, "predict_prior_flow"),
    ({"predict_backend": "tvm"}, "predict_backend"),
    ({"predict_backend": "onnxruntime", "predict_precision": "bf16"}, "predict_backend"),
])
def test_bad_settings_fail_before_any_episode_naming_the_key(tmp_path, kw, key):
    spec = EvalSpec(**{"scenarios": ("overtake",), "out_dir": str(tmp_path / "x"), **kw})
    with pytest.raises(EvalConfigError) as e:
        evaluate(spec, progress=False)
    assert str(e.value).startswith(key + "=")
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_checking_an_evaluation_without_learned_drivers_does_not_import_torch():
    # a DWA / oracle evaluation's start-up check (predict_precision included) stays torch-free
    code = ("import sys; from observenet.eval.closed_loop import EvalSpec; "
            "EvalSpec(scenarios=('overtake',), drivers=('dwa', 'oracle')).check(); "
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "False"


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "observenet.evaluate", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "HYDRA_FULL_ERROR": "0"})


@pytest.mark.slow
def test_the_command_line_writes_the_table_and_rejects_bad_input(tmp_path):
    r = run_cli("scenario=overtake", "drivers=[dwa]", "seeds=1", "max_ticks=10", f"out_dir={tmp_path}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| overtake" in (tmp_path / "results.md").read_text()
    info = json.loads((tmp_path / "run_info.json").read_text())  # what `observenet.weights screen` reads
    assert info["command"] == f"python -m observenet.evaluate scenario=overtake 'drivers=[dwa]' seeds=1 max_ticks=10 out_dir={tmp_path}"
    # without ckpt ObserveNet drives the default shipped model; an unknown name lists the shipped ones
    r = run_cli("drivers=[observenet]", "ckpt=no_such_model", f"out_dir={tmp_path / 'b'}")
    assert r.returncode == 2 and "no shipped model named 'no_such_model'" in r.stderr and "h5s" in r.stderr
    r = run_cli("seeds=abc", f"out_dir={tmp_path / 'c'}")
    assert r.returncode != 0 and "seeds" in r.stderr


@pytest.mark.slow
def test_training_ends_with_the_closed_loop_table(tiny_dataset, tmp_path):
    result = train(tiny_cfg(tiny_dataset, tmp_path, "trainer.max_epochs=1", "trainer.limit_train_batches=2",
                            "trainer.limit_val_batches=1", "run_test=false", "closed_loop.enabled=true",
                            "closed_loop.scenarios=[overtake]", "closed_loop.seeds=1", "closed_loop.max_ticks=25"))
    assert {(r["scenario"], r["driver"]) for r in result["closed_loop"]} == {("overtake", "dwa"),
                                                                            ("overtake", "observenet")}
    final = tmp_path / "closed_loop" / "final"
    assert (final / "results.md").exists() and len(read_rows(final)) == 2
    logged = next((tmp_path / "logs").glob("version_*/metrics.csv")).read_text().splitlines()[0]
    assert "closed_loop/overtake/dwa/collisions" in logged and "closed_loop/overtake/observenet/e_ct_m" in logged


@pytest.mark.slow
def test_a_local_multirun_writes_the_sweep_summary(tiny_dataset, tmp_path):
    sweep = tmp_path / "sweep"
    r = subprocess.run([sys.executable, "train.py", "-m", "hydra/launcher=local", "study_point=h1s,h2s", "data=tiny",
                        f"data.data_dir={tiny_dataset}", f"hydra.sweep.dir={sweep}", "callbacks.progress_bar=false",
                        "trainer.fast_dev_run=true", "closed_loop.enabled=true", "closed_loop.scenarios=[overtake]",
                        "closed_loop.seeds=1", "closed_loop.max_ticks=20"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    with (sweep / "summary.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted({float(x["horizon_s"]) for x in rows}) == [1.0, 2.0]
    assert {x["driver"] for x in rows} == {"dwa", "observenet"}
    assert (sweep / "summary.md").exists()
    assert (sweep / "fig10_ect_vs_horizon.png").stat().st_size > 0


@pytest.mark.parametrize("launcher,target", [("local", "joblib"), ("slurm", "submitit")])
def test_the_ablation_sweep_composes_with_both_launchers(launcher, target):
    from hydra import compose, initialize_config_dir

    from sim_pybullet.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["+experiment=ablation_study", f"hydra/launcher={launcher}"],
                      return_hydra_config=True)
    assert target in cfg.hydra.launcher._target_.lower()
    assert cfg.hydra.sweeper.params.study_point == "h1s,h2s,h5s,h10s,h20s,next_state_only"
    assert cfg.hydra.callbacks.sweep_summary._target_ == "observenet.eval.sweep.SweepSummary"


def test_evaluation_nmpc_is_bounded_by_iterations_unless_real_time():
    # a wall-clock limit turns a slow solve on a loaded machine into a fallback: not reproducible
    assert closed_loop.make_driver("dwa").nmpc.config.max_solve_time_s is None
    assert closed_loop.make_driver("oracle").nmpc.config.max_solve_time_s is None
    assert closed_loop.make_driver("dwa", real_time=True).nmpc.config.max_solve_time_s == 0.05


def test_const_vel_driver_needs_no_checkpoint_and_takes_the_horizon_and_flow_asked_for():
    EvalSpec(scenarios=("overtake",), drivers=("dwa", "const_vel")).check()  # no ckpt needed
    default = closed_loop.make_driver("const_vel")
    assert (default.name, default.predictor.k, default.predictor.flow) == ("const_vel", 10, "farneback")
    asked = closed_loop.make_driver("const_vel", oracle_horizon_s=2.0, predict_prior_flow="dis")
    assert (asked.predictor.k, asked.predictor.flow) == (4, "dis")


def test_temporal_overrides_reach_every_planning_driver():
    from observenet.planning import TemporalConfig

    for name in ("oracle", "const_vel"):
        driver = closed_loop.make_driver(name, temporal={"offset_slow_fraction": 0.7, "reach_speed_mps": None})
        assert driver.temporal.config == TemporalConfig(offset_slow_fraction=0.7, reach_speed_mps=None)
    assert closed_loop.make_driver("oracle").temporal.config == TemporalConfig()


def test_nmpc_overrides_reach_every_driver_and_keep_the_time_bound_off_unless_real_time():
    from observenet.control import NMPCConfig

    for name in ("dwa", "oracle", "const_vel"):
        driver = closed_loop.make_driver(name, nmpc={"w_jerk_per_mps3_2": 0.2, "w_steer_rate_per_radps2": 4.0})
        assert driver.nmpc.config == NMPCConfig(w_jerk_per_mps3_2=0.2, w_steer_rate_per_radps2=4.0,
                                                max_solve_time_s=None)
    assert closed_loop.make_driver("dwa").nmpc.config == NMPCConfig(max_solve_time_s=None)
    real = closed_loop.make_driver("dwa", real_time=True, nmpc={"horizon_steps": 10})
    assert real.nmpc.config == NMPCConfig(horizon_steps=10)  # the 0.05 s bound of a car's controller


# -- the ablation study without training: python -m observenet.evaluate study=ablation ----------

def test_the_study_points_are_the_training_sweeps_and_name_their_models():
    import yaml
    from hydra import compose, initialize_config_dir

    from observenet.eval.study import ABLATION_STUDY
    from sim_pybullet.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        sweep = compose("train", overrides=["+experiment=ablation_study"], return_hydra_config=True)
        assert sweep.hydra.sweeper.params.study_point.split(",") == [p.weights for p in ABLATION_STUDY]
        for p in ABLATION_STUDY:
            cfg = compose("train", overrides=[f"study_point={p.weights}", "train=false"])
            assert cfg.weights == p.weights and cfg.ablation.name == p.ablation
            horizon = cfg.frame_dt_s if cfg.ablation.next_state_only else cfg.horizon_s
            assert horizon == p.horizon_s, p
    assert yaml.safe_load((CONF_DIR / "study_point" / "h2s.yaml").read_text())["weights"] == "h2s"


def test_the_study_drives_each_shipped_model_once_and_dwa_once(tmp_path, monkeypatch):
    from observenet.eval import study

    monkeypatch.setattr("observenet.weights.shipped", lambda: ["h2s", "h5s"])
    calls = []
    base = EvalSpec(scenarios=("overtake",), seeds=3, first_seed=2, out_dir=str(tmp_path), workers=2)
    out = study.run_study(base, evaluate=lambda spec: calls.append(spec), log=lambda msg: None)
    assert [(Path(c.out_dir).name, c.drivers, c.ckpt) for c in calls] == [
        ("reference", ("dwa",), None), ("h2s", ("observenet", "no_kalman"), "h2s"),
        ("h5s", ("observenet", "no_kalman"), "h5s")]
    assert {(c.seeds, c.first_seed, c.workers, c.scenarios) for c in calls} == {(3, 2, 2, ("overtake",))}
    assert out["missing"] == ["h1s", "h10s", "h20s", "next_state_only"]
    # nothing ran, so every point is listed as missing, each with its horizon and ablation
    rows = {r["job"]: r for r in out["summary"]}
    assert all(r["status"] == "missing" for r in rows.values()) and len(rows) == 7
    assert (rows["h10s"]["horizon_s"], rows["next_state_only"]["horizon_s"]) == (10.0, 0.5)
    assert rows["next_state_only"]["ablation"] == "next_state_only" and math.isnan(rows["reference"]["horizon_s"])


def test_a_study_point_resumed_by_a_direct_evaluate_call_keeps_its_horizon(tmp_path):
    import yaml

    from observenet.eval.report_sweep import summarise_sweep
    from observenet.eval.study import ABLATION_STUDY, POINT_FILE, point_overrides

    point = tmp_path / "h10s"
    (point / ".hydra").mkdir(parents=True)  # what `evaluate ckpt=h10s out_dir=<point>` leaves
    (point / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["ckpt=h10s", f"out_dir={point}"]))
    (point / POINT_FILE).write_text(json.dumps(point_overrides(ABLATION_STUDY[3])))
    (row,) = summarise_sweep(tmp_path, run_dirs=[point])
    assert (row["horizon_s"], row["ablation"], row["weights"]) == (10.0, "none", "h10s")


def test_the_study_refuses_an_unknown_name_and_a_ckpt():
    from observenet.evaluate import study_points

    with pytest.raises(EvalConfigError, match=r"study='fig9': choose from ablation"):
        study_points("fig9", None)
    with pytest.raises(EvalConfigError, match=r"ckpt='h5s': study=ablation drives its own shipped models"):
        study_points("ablation", "h5s")


@pytest.mark.slow
def test_the_evaluation_only_study_runs_the_shipped_models_and_resumes(tmp_path):
    from observenet import weights
    from observenet.eval.study import ABLATION_STUDY

    shipped = [p for p in ABLATION_STUDY if p.weights in weights.shipped()]
    missing = [p.weights for p in ABLATION_STUDY if p not in shipped]
    assert {"h2s", "h5s"} <= {p.weights for p in shipped}  # at least two study points ship
    out = tmp_path / "study"
    args = [sys.executable, "-m", "observenet.evaluate", "study=ablation", "scenario=overtake", "seeds=1",
            "max_ticks=25", f"out_dir={out}"]
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert not missing or f"models not shipped yet, listed as missing: {', '.join(missing)}" in r.stderr
    with (out / "summary.csv").open(newline="") as f:
        rows = [x for x in csv.DictReader(f) if x["status"] == "ok"]
    got = {(x["job"], x["driver"], x["horizon_s"]) for x in rows}
    assert got == {("reference", "dwa", "nan")} | {(p.weights, d, str(p.horizon_s)) for p in shipped for d in p.drivers}
    assert len(read_rows(out / "h2s")) == 2 and read_rows(out / "h5s")[0]["model"] == "h5s"
    for name in ("fig10_ect_vs_horizon.png", "fig10_collisions_vs_horizon.png"):
        assert (out / name).stat().st_size > 0
    again = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stderr.count("skipping") == 1 + len(shipped), again.stderr[-3000:]  # every dir: all done


@pytest.mark.slow
def test_train_false_drives_the_study_points_model_into_the_run_dir(tmp_path):
    from conftest import as_dict, compose_train

    result = train(as_dict(compose_train([
        "study_point=h2s", "train=false", f"run_dir={tmp_path}", "callbacks.progress_bar=false",
        "closed_loop.enabled=true", "closed_loop.scenarios=[overtake]", "closed_loop.seeds=1",
        "closed_loop.max_ticks=20"])))
    assert {r["driver"] for r in result["closed_loop"]} == {"dwa", "observenet"}
    assert result["best_checkpoint"] is None and result["fit"] == {}
    rows = read_rows(tmp_path / "closed_loop" / "final")
    assert {r["model"] for r in rows} == {"", "h2s"}  # dwa uses no model
