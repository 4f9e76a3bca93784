"""The rollout (without Hydra): CSV rows and PNGs, resume, and failures recorded per episode."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from sim_pybullet.config import make_config
from sim_pybullet.rollout import CSV_NAME, DRIVERS, episode_stem, rollout
from sim_pybullet.runner import ReferenceDriver

REQUIRED = ("scenario", "seed", "driver", "collisions", "min_gap_m", "completion", "duration_s",
            "static_collisions", "end_reason", "safe_gap_m", "unsafe", "error")


def read_rows(out_dir: Path) -> list[dict[str, str]]:
    with (out_dir / CSV_NAME).open(newline="") as f:
        return list(csv.DictReader(f))


class RaisingDriver(ReferenceDriver):
    """Drives for a second, then raises in act()."""

    name = "raising"

    def act(self, observation):
        if observation.t_s >= 1.0 - 1e-6:  # world time accumulates 0.1 s steps
            raise RuntimeError("driver blew up")
        return super().act(observation)


def test_one_scenario_writes_csv_and_png(tmp_path):
    rows = rollout(make_config(scenario="overtake", seeds=1, out_dir=str(tmp_path)), progress=False)
    assert len(rows) == 1
    table = read_rows(tmp_path)
    assert set(REQUIRED) <= set(table[0])
    (row,) = table
    assert (row["scenario"], row["seed"], row["driver"]) == ("overtake", "0", "reference")
    assert row["error"] == ""
    assert row["end_reason"] in {"route_completed", "collision", "timeout"}
    assert 0.0 <= float(row["completion"]) <= 1.0
    assert float(row["duration_s"]) > 0
    assert row["unsafe"] == str(float(row["min_gap_m"]) < float(row["safe_gap_m"]))
    png = tmp_path / f"{episode_stem('overtake', 'reference', 0)}.png"
    assert png.name == "overtake_reference_seed000.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert row["png"] == png.name


def test_resume_skips_rows_already_present(tmp_path, capsys):
    cfg = dict(scenario="overtake", out_dir=str(tmp_path), plot=False)
    assert len(rollout(make_config(seeds=1, **cfg), progress=False)) == 1
    rows = rollout(make_config(seeds=2, **cfg), progress=False)
    assert [r["seed"] for r in rows] == [1]
    assert "skipping 1 of 2" in capsys.readouterr().err
    assert rollout(make_config(seeds=2, **cfg), progress=False) == []
    assert "skipping 2 of 2" in capsys.readouterr().err
    assert [r["seed"] for r in read_rows(tmp_path)] == ["0", "1"]
    # another driver is another row key
    drivers = {**DRIVERS, "other": ReferenceDriver}
    rows = rollout(make_config(seeds=1, driver="other", **cfg), drivers=drivers, progress=False)
    assert [(r["seed"], r["driver"]) for r in rows] == [(0, "other")]


def test_resume_survives_a_torn_last_line(tmp_path):
    cfg = dict(scenario="overtake", out_dir=str(tmp_path), plot=False)
    rollout(make_config(seeds=1, **cfg), progress=False)
    with (tmp_path / CSV_NAME).open("a") as f:
        f.write("overtake,")  # an interrupted write
    rows = rollout(make_config(seeds=1, first_seed=1, **cfg), progress=False)
    assert [r["seed"] for r in rows] == [1]
    assert rollout(make_config(seeds=1, **cfg), progress=False) == []


def test_driver_error_is_recorded_and_rollout_continues(tmp_path):
    drivers = {**DRIVERS, "raising": RaisingDriver}
    rows = rollout(make_config(scenario="overtake", seeds=2, driver="raising", out_dir=str(tmp_path)),
                   drivers=drivers, progress=False)
    assert [r["seed"] for r in rows] == [0, 1]
    for row in read_rows(tmp_path):
        assert row["end_reason"] == "error"
        assert "RuntimeError: driver blew up" in row["error"]
        assert float(row["duration_s"]) == pytest.approx(1.0)
        stem = episode_stem("overtake", "raising", int(row["seed"]))
        assert (tmp_path / f"{stem}.png").exists()  # the partial episode is still plotted
        assert "Traceback" in (tmp_path / f"{stem}.error.txt").read_text()


def test_build_and_factory_errors_are_recorded(tmp_path):
    def broken_factory():
        raise OSError("no model file")

    cfg = make_config(scenario="overtake", seeds=1, out_dir=str(tmp_path / "a"), plot=False)
    cfg.scenario.params = {"no_such_param": 1}
    (row,) = rollout(cfg, progress=False)
    assert row["end_reason"] == "error" and "build failed" in row["error"]
    assert "no_such_param" in row["error"]
    rows = rollout(make_config(scenario="overtake", seeds=2, driver="broken", plot=False,
                               out_dir=str(tmp_path / "b")),
                   drivers={"broken": broken_factory}, progress=False)
    assert [("OSError: no model file" in r["error"]) for r in rows] == [True, True]
    assert len(read_rows(tmp_path / "b")) == 2
