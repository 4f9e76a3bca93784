"""The benchmark runs end to end and reports sane numbers (no timing thresholds: CI machines vary)."""

from __future__ import annotations

import json
import math

import pytest

from sim_pybullet import bench
from sim_pybullet.lidar import LidarConfig

KEYS = ("ticks_per_s", "rays_per_s", "lidar_overhead_ratio", "n_rays", "scan_ms", "raw_ms",
        "num_threads", "n_bodies")


def _check(result: dict, n_rays: int) -> None:
    for key in KEYS:
        assert key in result, key
    for key in ("ticks_per_s", "rays_per_s", "lidar_overhead_ratio", "scan_ms", "raw_ms", "tick_ms"):
        assert math.isfinite(result[key]) and result[key] > 0, (key, result[key])
    assert result["n_rays"] == n_rays
    assert result["n_bodies"] > 5  # ground, roadside boxes and the five cars of multi_vehicle
    assert set(result["threads_scan_ms"]) == {"0", "1"}
    # Derived numbers are consistent with the medians they come from (no timing thresholds).
    assert result["scan_ms"] == result["threads_scan_ms"][str(result["num_threads"])]
    assert result["rays_per_s"] == pytest.approx(n_rays / (result["scan_ms"] / 1e3), rel=1e-2)  # ms rounded to 3 places
    assert result["lidar_overhead_ratio"] == pytest.approx(result["scan_ms"] / result["raw_ms"], rel=1e-2)


def test_measure_tiny():
    cfg = LidarConfig(channels=4, azimuth_steps=90)
    result = bench.measure(ticks=2, repeats=2, config=cfg, thread_options=(0, 1))
    _check(result, 360)
    json.dumps(result)  # serialisable as printed


def test_measure_rejects_zero_counts():
    with pytest.raises(ValueError):
        bench.measure(ticks=0, repeats=1)


def test_main_prints_one_json_line(capsys, monkeypatch):
    real = bench.measure
    monkeypatch.setattr(bench, "measure", lambda **kw: real(**kw, thread_options=(0, 1)))
    bench.main(["--ticks", "2", "--repeats", "2", "--channels", "2", "--azimuth-steps", "36"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    _check(json.loads(lines[0]), 72)


@pytest.mark.slow
def test_model_bench_reports_every_flow_precision_and_backend():
    from observenet.model import bench as model_bench

    out = model_bench.main(["--horizon-s", "1", "--steps", "1", "--repeats", "2", "--batch-size", "2"])
    from observenet.config import ModelConfig

    assert out["prior_flow"] == ModelConfig().prior_flow == "farneback" and out["n_parameters"] > 1000
    for key in ("train_samples_per_s", "predict_ms_median", "predict_bf16_ms_p95",
                "predict_dis_ms_median", "predict_dis_bf16_ms_median",
                "predict_farneback_half_ms_median", "predict_farneback_half_bf16_ms_median",
                "predict_onnxruntime_ms_median", "predict_dis_onnxruntime_ms_p95",
                "predict_farneback_half_onnxruntime_ms_median"):
        assert math.isfinite(out[key]) and out[key] > 0, key
    assert out["predict_ms_median"] <= out["predict_ms_p95"]
