"""observenet.eval.report on hand-built evaluation and sweep directories (known numbers)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from observenet.eval import report, report_fig8, report_trajectories

COLUMNS = ["scenario", "seed", "driver", "collisions", "static_collisions", "e_ct_m", "e_phi_rad", "e_heading_rad", "e_a_mps2",
           "e_delta_rad", "completion_pct", "route_completed", "min_gap_m", "min_ttc_s", "nmpc_fallbacks",
           "planner_fallbacks", "profile_fallbacks", "tick_ms_median", "tick_ms_p95", "end_reason",
           "duration_s", "wall_s", "video", "error"]

# (scenario, seed, driver, collisions, e_ct, e_phi, e_a, e_delta, completion, min_gap, min_ttc, nmpc_fb, tick_ms)
EPISODES = [
    ("overtake", 0, "observenet", 0, 0.10, 0.010, 0.0010, 0.0020, 100.0, 2.0, "inf", 1, 10.0),
    ("overtake", 1, "observenet", 0, 0.20, 0.030, 0.0030, 0.0040, 100.0, 3.0, 4.0, 0, 12.0),
    ("overtake", 2, "observenet", 0, 0.30, 0.020, 0.0020, 0.0030, 100.0, 4.0, 2.0, 2, 30.0),
    ("overtake", 0, "dwa", 1, 0.05, 0.050, 0.0050, 0.0010, 40.0, 0.0, 0.5, 0, 3.0),
    ("overtake", 1, "dwa", 0, 0.07, 0.070, 0.0070, 0.0030, 100.0, 1.0, 1.5, 0, 5.0),
    ("overtake", 2, "dwa", 2, 0.09, 0.090, 0.0090, 0.0020, 70.0, 0.0, 0.2, 0, 4.0),
    ("opposite", 0, "dwa", 0, 0.50, 0.004, 0.0060, 0.0010, 100.0, 2.5, "inf", 0, 3.5),
    ("opposite", 0, "observenet", 0, 0.13, 0.005, 0.0008, 0.0008, 100.0, 1.5, 3.0, 0, 11.0),
]


def _row(sc, seed, drv, nc, ect, ephi, ea, ed, comp, gap, ttc, fb, tick, error=""):
    r = dict(scenario=sc, seed=seed, driver=drv, collisions=nc, static_collisions=seed % 2, e_ct_m=ect, e_phi_rad=ephi,
             e_heading_rad=ephi / 2, e_a_mps2=ea, e_delta_rad=ed, completion_pct=comp,
             route_completed=comp == 100.0, min_gap_m=gap, min_ttc_s=ttc, nmpc_fallbacks=fb,
             planner_fallbacks=0, profile_fallbacks=0, tick_ms_median=tick, tick_ms_p95=2 * tick,
             end_reason="collision" if nc else "route_completed", duration_s=20.0, wall_s=5.0,
             video="", error=error)
    return r


def _error_row(sc, seed, drv, error):
    """An episode that raised: identity, end_reason and error filled, every metric cell empty."""
    r = {k: "" for k in COLUMNS}
    r.update(scenario=sc, seed=seed, driver=drv, end_reason="error", error=error)
    return r


def _series(n: int, seed: int, drv: str, y0: float = 0.0) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.1
    x = 10.0 + 10.0 * t
    y = y0 + 0.5 * np.sin(t + seed) + (0.3 if drv == "dwa" else 0.0)
    ego = np.stack([x, y, np.full(n, 10.0), np.zeros(n), np.zeros(n)], 1)
    route = np.stack([np.linspace(0.0, 150.0, 301), np.full(301, y0)], 1)
    return dict(t_s=t, e_ct=y - y0, e_phi=0.01 * np.cos(t), e_a=np.abs(np.sin(t)) * 1e-3,
                e_delta=np.abs(np.cos(t)) * 1e-3, ego=ego, agents=np.zeros((n, 1, 4)), route_xy=route)


def _write_eval_dir(d, episodes=EPISODES, extra_rows=(), torn=False, lengths=None):
    d.mkdir(parents=True, exist_ok=True)
    (d / "series").mkdir(exist_ok=True)
    rows = [_row(*e) for e in episodes] + list(extra_rows)
    with open(d / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
        if torn:
            f.write("overtake,9,observenet,0,0.1")  # a writer killed mid-row
    for i, r in enumerate(rows):
        n = (lengths or {}).get((r["scenario"], r["driver"], r["seed"]), 40 + 10 * r["seed"])
        np.savez(d / "series" / f"{r['scenario']}_{r['driver']}_seed{r['seed']:03d}.npz",
                 **_series(n, r["seed"], r["driver"]))
    return rows


def _by(agg, sc, drv):
    (r,) = [a for a in agg if a["scenario"] == sc and a["driver"] == drv]
    return r


# --------------------------------------------------------------------------- reading


def test_read_episodes_types_and_torn_line(tmp_path):
    err = _error_row("overtake", 3, "observenet", "RuntimeError: boom")
    _write_eval_dir(tmp_path, extra_rows=[err], torn=True)
    rows = report.read_episodes(tmp_path)
    assert len(rows) == len(EPISODES) + 1  # the torn line is dropped
    r = rows[0]
    assert r["scenario"] == "overtake" and r["driver"] == "observenet"
    assert isinstance(r["seed"], int) and isinstance(r["collisions"], int) and isinstance(r["nmpc_fallbacks"], int)
    assert r["route_completed"] is True and rows[3]["route_completed"] is False
    assert r["min_ttc_s"] == math.inf and isinstance(r["e_ct_m"], float)
    e = rows[-1]
    assert e["error"] == "RuntimeError: boom" and e["collisions"] is None and math.isnan(e["e_ct_m"])
    assert e["route_completed"] is None


def test_read_episodes_torn_inside_quoted_cell(tmp_path):
    _write_eval_dir(tmp_path)
    with open(tmp_path / "episodes.csv", "a") as f:
        f.write('opposite,1,dwa,0,0.1,0.1,0.1,0.1,0.1,100,True,1,1,0,0,0,1,1,route_completed,1,1,,"Trace\nline')
    assert len(report.read_episodes(tmp_path)) == len(EPISODES)
    (tmp_path / "empty.csv").write_text("")
    assert report.read_episodes(tmp_path / "empty.csv") == []


# --------------------------------------------------------------------------- aggregate


def test_aggregate_numbers(tmp_path):
    err = _error_row("overtake", 3, "observenet", "boom")
    _write_eval_dir(tmp_path, extra_rows=[err])
    agg = report.aggregate(report.read_episodes(tmp_path))
    # order: scenarios as first seen, dwa before observenet
    assert [(a["scenario"], a["driver"]) for a in agg] == [
        ("overtake", "dwa"), ("overtake", "observenet"), ("opposite", "dwa"), ("opposite", "observenet")]
    ob = _by(agg, "overtake", "observenet")
    assert ob["episodes"] == 4 and ob["errors"] == 1 and ob["valid"] == 3 and ob["seeds"] == "0-3"
    assert ob["collisions"] == 0 and ob["episodes_with_collision"] == 0
    assert ob["e_ct_m_mean"] == pytest.approx(0.2)
    assert ob["e_ct_m_std"] == pytest.approx(np.std([0.1, 0.2, 0.3]))
    assert ob["e_phi_rad_mean"] == pytest.approx(0.02)
    assert ob["e_a_mps2_mean"] == pytest.approx(0.002) and ob["e_delta_rad_mean"] == pytest.approx(0.003)
    assert ob["completion_pct_mean"] == pytest.approx(100.0) and ob["completion_pct_std"] == pytest.approx(0.0)
    assert ob["route_completed_mean"] == pytest.approx(1.0)
    assert ob["tick_ms_median"] == pytest.approx(12.0) and ob["tick_ms_p95"] == pytest.approx(24.0)
    assert ob["nmpc_fallbacks_mean"] == pytest.approx(1.0) and ob["fallbacks_total"] == 3
    # inf min_ttc: finite mean, minimum and the inf count
    assert ob["min_ttc_s_mean"] == pytest.approx(3.0) and ob["min_ttc_s_min"] == pytest.approx(2.0)
    assert ob["min_ttc_s_n_inf"] == 1
    assert ob["min_gap_m_mean"] == pytest.approx(3.0) and ob["min_gap_m_min"] == pytest.approx(2.0)
    dwa = _by(agg, "overtake", "dwa")
    assert dwa["collisions"] == 3 and dwa["episodes_with_collision"] == 2 and dwa["errors"] == 0
    assert dwa["static_collisions"] == 1  # summed apart from N_C
    assert dwa["completion_pct_mean"] == pytest.approx(70.0)
    assert dwa["completion_pct_std"] == pytest.approx(np.std([40.0, 100.0, 70.0]))
    assert dwa["route_completed_mean"] == pytest.approx(1 / 3)
    assert dwa["tick_ms_median"] == pytest.approx(4.0)
    op = _by(agg, "opposite", "dwa")
    assert op["min_ttc_s_mean"] == math.inf and op["min_ttc_s_n_inf"] == 1 and op["e_ct_m_std"] == 0.0


def test_aggregate_driver_order_and_all_errors():
    rows = [dict(scenario="s", seed=0, driver=d, collisions=0, e_ct_m=0.1, error="")
            for d in ("zeta", "oracle", "next_state_only", "observenet", "alpha", "no_kalman", "dwa")]
    rows.append(dict(scenario="s", seed=0, driver="broken", collisions=None, e_ct_m=math.nan, error="x"))
    agg = report.aggregate(rows)
    assert [a["driver"] for a in agg] == ["dwa", "observenet", "no_kalman", "next_state_only", "oracle",
                                          "zeta", "alpha", "broken"]
    b = agg[-1]
    assert b["valid"] == 0 and b["errors"] == 1 and b["collisions"] == 0 and math.isnan(b["e_ct_m_mean"])
    assert "| broken |" in report.results_markdown(agg).replace("  ", " ")


def test_fmt_num():
    assert report.fmt_num(0.0612) == "0.061"
    assert report.fmt_num(0.6) == "0.60"
    assert report.fmt_num(100.0, sig=3) == "100"
    assert report.fmt_num(24.56, sig=3) == "24.6"
    assert report.fmt_num(0.00001) == "1.0e-05"
    assert report.fmt_num(0) == "0" and report.fmt_num(math.inf) == "inf" and report.fmt_num(math.nan) == "–"
    assert report.fmt_mean_std(0.2, 0.0816) == "0.20 ± 0.082"


# --------------------------------------------------------------------------- tables


def test_write_results_csv_and_md(tmp_path):
    _write_eval_dir(tmp_path)
    agg = report.write_results(tmp_path)
    with open(tmp_path / "results.csv") as f:
        back = list(csv.DictReader(f))
    assert len(back) == len(agg) == 4
    assert set(agg[0]) <= set(back[0])
    assert float(back[1]["e_ct_m_mean"]) == pytest.approx(0.2)
    assert back[2]["min_ttc_s_mean"] == "inf"
    md = (tmp_path / "results.md").read_text()
    print(md)
    assert "3 seeds" in md.splitlines()[2] or "1-3 seeds" in md.splitlines()[2]
    lines = {(ln.split("|")[1].strip(), ln.split("|")[2].strip()): ln for ln in md.splitlines()
             if ln.startswith("| ") and ln.count("|") > 10}
    dwa = lines[("overtake", "dwa")]
    ob = [ln for ln in md.splitlines() if "| observenet |" in ln][0]
    # N_C summed, best (observenet's 0) bold; dwa's lower e_ct bold
    assert "| 3 |" in dwa and "| **0** |" in ob
    assert "**0.070 ± 0.016**" in dwa  # e_ct mean/std of 0.05, 0.07, 0.09
    assert "| 0.20 ± 0.082 |" in ob
    assert "**0.020 ± 0.0082**" in ob  # e_phi
    assert "**0.0020 ± 0.00082** / 0.0030 ± 0.00082" in ob
    assert "0.0070 ± 0.0016 / **0.0020 ± 0.00082**" in dwa
    assert "| **100 ± 0** |" in ob and "| 70.0 ± 24.5 |" in dwa
    assert "| 2/3 | 1 |" in dwa and "| 0/3 | 1 |" in ob  # collided episodes, static hits (seed 1)
    assert "| 3.0 (2.0) |" in ob  # min gap mean (worst)
    assert "| 12.0 (p95 24.0) |" in ob  # tick ms
    # opposite: both completed 100 %: nothing bold in C_100%
    opp = [ln for ln in md.splitlines() if ln.startswith("| opposite |")][0]
    assert "**100" not in opp


# --------------------------------------------------------------------------- plots


def _png_ok(path):
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fig8_different_lengths(tmp_path):
    _write_eval_dir(tmp_path, lengths={("overtake", "dwa", 0): 5})
    p = report.plot_fig8(tmp_path, "overtake")
    assert p == tmp_path / "fig8_overtake.png"
    _png_ok(p)


def test_stack_aligns_on_tick_index():
    mean, std, cnt = report_fig8._stack([np.array([1.0, 2.0, 3.0]), np.array([3.0])])
    assert np.allclose(mean, [2.0, 2.0, 3.0]) and np.allclose(std, [1.0, 0.0, 0.0]) and list(cnt) == [2, 1, 1]


def _straight_layout(name, seed):
    """A stand-in for the scenario's layout: one straight 160 m road, and a 150 m route on it."""
    from sim_pybullet.layout import Layout, Road
    lay = Layout()
    lay.roads.append(Road("main", (0.0, 0.0), 0.0, 160.0))
    return lay, np.array([[0.0, 0.0], [150.0, 0.0]])


def test_trajectories_fake_layout(tmp_path, monkeypatch):
    _write_eval_dir(tmp_path)
    calls = []

    def fake_layout(name, seed):
        calls.append((name, seed))
        return _straight_layout(name, seed)

    monkeypatch.setattr(report_trajectories, "_load_layout", fake_layout)
    p = report.plot_trajectories(tmp_path, "overtake")
    assert calls == [("overtake", 0)]
    _png_ok(p)


def test_trajectories_draw_the_layout_with_sim_pybullet_draw_scene(tmp_path, monkeypatch):
    import sim_pybullet.plot as sim_plot

    _write_eval_dir(tmp_path)
    drawn = []
    real = sim_plot.draw_scene

    def spy(ax, layout, route_xy):
        drawn.append(len(route_xy))
        return real(ax, layout, route_xy)

    monkeypatch.setattr(report_trajectories, "_load_layout", _straight_layout)
    monkeypatch.setattr(sim_plot, "draw_scene", spy)
    _png_ok(report.plot_trajectories(tmp_path, "overtake"))
    assert drawn == [301]  # the route of the series files, drawn once with the layout


def test_trajectories_without_layout(tmp_path, monkeypatch):
    _write_eval_dir(tmp_path)

    def broken(name, seed):
        raise RuntimeError("no physics here")

    monkeypatch.setattr(report_trajectories, "_load_layout", broken)
    _png_ok(report.plot_trajectories(tmp_path, "opposite"))


def test_trajectories_real_scenario(tmp_path):
    _write_eval_dir(tmp_path, episodes=[e for e in EPISODES if e[0] == "overtake" and e[1] < 2])
    _png_ok(report.plot_trajectories(tmp_path, "overtake"))


def test_write_report_catches_plot_failures(tmp_path, monkeypatch):
    _write_eval_dir(tmp_path)
    (tmp_path / "series" / "opposite_dwa_seed000.npz").unlink()
    (tmp_path / "series" / "opposite_observenet_seed000.npz").unlink()
    monkeypatch.setattr(report_trajectories, "_load_layout", lambda n, s: (_ for _ in ()).throw(RuntimeError("x")))
    out = report.write_report(tmp_path)
    assert (tmp_path / "results.csv").exists() and (tmp_path / "results.md").exists()
    assert len(out["results"]) == 4
    _png_ok(out["figures"]["overtake"]["fig8"])
    _png_ok(out["figures"]["overtake"]["trajectories"])
    assert "fig8_opposite" in out["errors"]  # no series: reported, not raised
    _png_ok(out["outcomes"])
    _png_ok(out["figures"]["opposite"]["trajectories"])  # route-less, trace-less, still drawn


def test_outcomes_count_collided_timed_out_and_completed_per_scenario_and_driver(tmp_path):
    from observenet.eval.report_outcomes import outcome, outcome_counts, plot_outcomes

    timeout = _row("overtake", 3, "dwa", 0, 0.1, 0.01, 0.001, 0.001, 60.0, 1.0, 2.0, 0, 4.0)
    timeout["end_reason"] = "timeout"
    hit_late = _row("opposite", 1, "dwa", 1, 0.1, 0.01, 0.001, 0.001, 100.0, 0.0, 0.1, 0, 4.0)
    hit_late["end_reason"] = "route_completed"  # touched, then completed: a collision all the same
    _write_eval_dir(tmp_path, extra_rows=[timeout, hit_late, _error_row("overtake", 4, "dwa", "boom")])
    rows = report.read_episodes(tmp_path)
    assert [outcome(r) for r in rows[-3:-1]] == ["timed_out", "collided"]
    counts = outcome_counts(rows)
    assert counts[("overtake", "dwa")] == {"collided": 2, "timed_out": 1, "completed": 1}  # the error left out
    assert counts[("overtake", "observenet")] == {"collided": 0, "timed_out": 0, "completed": 3}
    assert counts[("opposite", "dwa")] == {"collided": 1, "timed_out": 0, "completed": 1}
    _png_ok(plot_outcomes(tmp_path))


def test_report_keeps_its_public_names():
    from observenet.eval import report_aggregate, report_csv, report_sweep, report_table

    for name in report.__all__:
        assert hasattr(report, name), name
    assert report.read_episodes is report_csv.read_episodes and report.aggregate is report_aggregate.aggregate
    assert report.write_results is report_table.write_results and report.summarise_sweep is report_sweep.summarise_sweep
    assert report.plot_trajectories is report_trajectories.plot_trajectories and report.plot_fig8 is report_fig8.plot_fig8


# --------------------------------------------------------------------------- sweeps


def _job(sweep, n, overrides, with_results=True, scale=1.0):
    job = sweep / str(n)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if with_results:
        eps = [(sc, seed, drv, nc, ect * scale, *rest) for sc, seed, drv, nc, ect, *rest in EPISODES]
        _write_eval_dir(job / report.JOB_EVAL_DIR, episodes=eps)
        report.write_results(job / report.JOB_EVAL_DIR)
    return job


def test_parse_horizon():
    assert report.parse_horizon("5s") == 5.0 and report.parse_horizon("1") == 1.0
    assert report.parse_horizon("500ms") == 0.5 and report.parse_horizon(20) == 20.0
    assert math.isnan(report.parse_horizon("long")) and math.isnan(report.parse_horizon(None))


def test_summarise_sweep(tmp_path):
    _job(tmp_path, 0, ["horizon=1s", "ablation=no_kalman"], scale=1.0)
    _job(tmp_path, 1, ["horizon=5s", "ablation=no_kalman"], scale=2.0)
    (tmp_path / "multirun.yaml").write_text("hydra: {}\n")
    rows = report.summarise_sweep(tmp_path)
    assert len(rows) == 2 * 4
    with open(tmp_path / "summary.csv") as f:
        back = list(csv.DictReader(f))
    assert len(back) == 8
    assert {r["horizon"] for r in back} == {"1s", "5s"} and {r["ablation"] for r in back} == {"no_kalman"}
    assert sorted({float(r["horizon_s"]) for r in back}) == [1.0, 5.0]
    r5 = [r for r in rows if r["horizon_s"] == 5.0 and r["scenario"] == "overtake" and r["driver"] == "observenet"][0]
    assert r5["e_ct_m_mean"] == pytest.approx(0.4) and r5["status"] == "ok" and r5["job"] == "1"
    _png_ok(tmp_path / "fig10_ect_vs_horizon.png")
    _png_ok(tmp_path / "fig10_collisions_vs_horizon.png")
    md = (tmp_path / "summary.md").read_text()
    assert "2 job dirs, 2 with results, 0 missing" in md and md.count("| no_kalman |") == 8


def test_fig10_draws_a_line_per_driver_and_ablation_not_per_study_point():
    from observenet.eval.report_sweep import line_keys

    keys = ["horizon", "ablation", "study_point", "weights", "train", "seed", "model.lr"]
    assert line_keys(keys) == ["ablation", "model.lr"]


def test_summarise_sweep_missing_job(tmp_path):
    _job(tmp_path, 0, ["horizon=1s"])
    _job(tmp_path, 1, ["horizon=2s", "+seed=3"])
    _job(tmp_path, 2, ["horizon=5s"], with_results=False)
    rows = report.summarise_sweep(tmp_path)
    missing = [r for r in rows if r["status"] == "missing"]
    assert len(missing) == 1 and missing[0]["job"] == "2" and missing[0]["horizon_s"] == 5.0
    assert len(rows) == 2 * 4 + 1 and any(r.get("seed") == "3" for r in rows)
    md = (tmp_path / "summary.md").read_text()
    assert "1 missing" in md and "- job 2 (horizon=5s)" in md
    _png_ok(tmp_path / "fig10_ect_vs_horizon.png")


def test_summarise_sweep_from_episodes_and_run_dirs(tmp_path):
    job = _job(tmp_path, 0, ["horizon=10s"])
    (job / report.JOB_EVAL_DIR / "results.csv").unlink()  # aggregated from episodes.csv instead
    rows = report.summarise_sweep(tmp_path, run_dirs=["0"])
    assert len(rows) == 4 and {r["source"] for r in rows} == {"episodes.csv"}
