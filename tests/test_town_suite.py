"""The town suite in the evaluation (issue 30): ``python -m observenet.evaluate suite=town``
composes to the town's routes and repeats, refuses the drivers that cannot run there, writes
the infraction columns, the driving score table and Fig. 9, resumes, and hides the lights and
signs from the drivers that do not read them."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

import observenet.evaluate  # noqa: F401  (registers the schema and the first_not_none resolver)
from observenet import registry
from observenet.drivers import DriverWrapper
from observenet.eval import closed_loop, report
from observenet.eval.closed_loop import EvalConfigError, EvalSpec, evaluate
from observenet.eval.metrics import METRIC_KEYS, TOWN_KEYS, town_metrics
from observenet.eval.report_town import INFRACTION_LABELS, town_aggregate
from observenet.evaluate import spec_from_config
from sim_pybullet import infractions as inf
from sim_pybullet.config import CONF_DIR
from sim_pybullet.runner import EpisodeLog, ReferenceDriver, run_episode
from sim_pybullet.scenarios import town as town_scenarios


def compose_eval(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("evaluate", overrides=overrides)


def read_rows(out: Path) -> list[dict]:
    with (out / "episodes.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_suite_town_composes_to_the_40_routes_and_three_repeats(tmp_path):
    spec = spec_from_config(compose_eval([f"out_dir={tmp_path}", "suite=town", "drivers=[dwa,const_vel]"]))
    assert len(spec.scenarios) == 40 and spec.scenarios[0] == "town_r00" and spec.scenarios[-1] == "town_r39"
    assert spec.seeds == 3 and spec.first_seed == 0 and spec.scenario_params == {}
    spec.check()
    assert len(closed_loop._episodes(spec)) == 40 * 3 * 2
    few = spec_from_config(compose_eval([f"out_dir={tmp_path}", "suite=town", "routes=[r07,r00]", "repeats=2"]))
    assert few.scenarios == ("town_r00", "town_r07") and few.seeds == 2  # the file's order


@pytest.mark.parametrize("overrides, message", [
    (["suite=town", "drivers=[dwa,oracle]"], "drivers=['dwa', 'oracle']: driver 'oracle' cannot run in the town"),
    (["suite=town", "drivers=[wor_values]"], "driver 'wor_values' cannot run in the town"),
    (["suite=town", "routes=[r00,r40]"], "routes=['r00', 'r40']: route 'r40' is not a route of"),
    (["suite=town", "routes=[]"], "routes=[]: choose routes of"),
    (["scenario=overtake", "repeats=3"], "repeats=3: the town's episodes per route"),
    (["scenario=overtake", "routes=[r00]"], "routes=['r00']: picks routes of the town"),
    (["suite=town", "+scenario.params.ego_speed_mps=[9,10]"], "scenario.params={'ego_speed_mps': [9, 10]}: "
                                                               "the town routes take no builder overrides"),
    (["scenario.name=town_r99"], "or a town route town_r00 ... town_r39"),
])
def test_bad_town_settings_fail_before_any_episode_naming_the_key(tmp_path, monkeypatch, overrides, message):
    monkeypatch.setattr(closed_loop, "run_one", lambda *a: pytest.fail("an episode ran"))
    with pytest.raises(EvalConfigError) as err:
        evaluate(spec_from_config(compose_eval([f"out_dir={tmp_path / 'x'}", *overrides])), progress=False)
    assert message in str(err.value)
    assert not (tmp_path / "x" / "episodes.csv").exists()
    assert registry.reading_traffic_plans() == ("oracle", "wor_values")


def test_town_metrics_count_the_events_and_score_them():
    log = EpisodeLog("town_r00", 0, "dwa", 0.1, np.zeros((2, 2)), 7.0, 2.0, [])
    log.completion = 0.5
    log.infractions = [inf.Infraction(1.0, kind, "x", 0.0, 0.0) for kind in
                       (inf.COLLISION_PEDESTRIAN, inf.COLLISION_VEHICLE, inf.COLLISION_VEHICLE, inf.RED_LIGHT,
                        inf.BLOCKED)]
    m = town_metrics(log)
    assert tuple(m) == TOWN_KEYS
    assert [m[k] for k in inf.KINDS] == [1, 2, 0, 1, 0, 1, 0]
    assert m["infraction_penalty"] == pytest.approx(0.5 * 0.6**2 * 0.7)  # 0.126; blocked has no coefficient
    assert m["driving_score"] == pytest.approx(0.063) and m["route_completion"] == 0.5


def _town_row(route: str, seed: int, driver: str, completion: float, error: str = "", **counts) -> dict:
    c = {k: counts.get(k, 0) for k in inf.KINDS}
    p = inf.infraction_penalty(c)
    return {"scenario": route, "seed": seed, "driver": driver, **c, "route_completion": completion,
            "infraction_penalty": p, "driving_score": completion * p, "completion_pct": 100 * completion,
            "collisions": c["collision_vehicle"], "end_reason": "timeout", "error": error}


def test_the_town_report_averages_repeats_then_routes_from_episodes_csv_alone(tmp_path):
    rows = [_town_row("town_r00", 0, "dwa", 1.0, red_light=1),  # DS 0.7
            _town_row("town_r00", 1, "dwa", 0.5),  # DS 0.5 -> route r00: DS 0.6, RC 0.75, IP 0.85, red 0.5
            _town_row("town_r01", 0, "dwa", 0.2, collision_pedestrian=2),  # DS 0.05, IP 0.25
            _town_row("town_r01", 1, "dwa", 0.9, error="RuntimeError: boom"),  # left out
            _town_row("town_r00", 0, "const_vel", 1.0), _town_row("town_r01", 0, "const_vel", 1.0, stop_sign=1),
            {"scenario": "overtake", "seed": 0, "driver": "dwa", "collisions": 0, "completion_pct": 80.0,
             "end_reason": "timeout", "error": ""}]
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with (tmp_path / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    written = report.write_report(tmp_path)
    assert not [k for k in written["errors"] if "town" in k]  # (overtake's plots lack their series files here)
    dwa, cv = town_aggregate(report.read_episodes(tmp_path))
    assert (dwa["driver"], dwa["routes"], dwa["episodes"], dwa["errors"], dwa["repeats"]) == ("dwa", 2, 4, 1, "1-2")
    assert dwa["driving_score_mean"] == pytest.approx((0.6 + 0.05) / 2)  # 0.325
    assert dwa["driving_score_std"] == pytest.approx(0.275)
    assert dwa["route_completion_mean"] == pytest.approx((0.75 + 0.2) / 2)
    assert dwa["infraction_penalty_mean"] == pytest.approx((0.85 + 0.25) / 2)
    assert dwa["red_light_per_route"] == pytest.approx(0.25) and dwa["collision_pedestrian_per_route"] == 1.0
    assert cv["driving_score_mean"] == pytest.approx(0.9) and cv["stop_sign_per_route"] == 0.5
    md = (tmp_path / "results.md").read_text()
    assert "# Closed-loop evaluation (Table I)" in md and "| overtake | dwa |" in md  # the six scenarios' table
    assert "| dwa | 32.5 ± 27.5 | 47.5 ± 27.5 | 0.550 ± 0.300 | 2 | 1-2 | 4 (1 error) |" in md
    assert "| const_vel | 90.0 ± 10.00 | 100 ± 0 | 0.900 ± 0.100 | 2 | 1 | 2 |" in md  # std 9.999...: fmt_num
    assert "| dwa | 0 | 1.0 | 0 | 0.25 | 0 | 0 | 0 |" in md  # infractions per route, Fig. 9's order
    assert list(INFRACTION_LABELS) == ["collision_layout", "collision_pedestrian", "collision_vehicle", "red_light",
                                       "stop_sign", "blocked", "route_deviation"]
    assert set(INFRACTION_LABELS) == set(inf.KINDS)
    assert (tmp_path / "fig9_town.png").stat().st_size > 5000
    assert set(written["figures"]) == {"overtake"}  # the per-scenario plots are the six scenarios'
    town_csv = list(csv.DictReader((tmp_path / "results_town.csv").open()))
    assert [r["driver"] for r in town_csv] == ["dwa", "const_vel"]
    assert float(town_csv[0]["driving_score_mean"]) == pytest.approx(0.325)


def test_two_town_routes_run_write_the_report_and_resume(tmp_path):
    out = tmp_path / "town"
    spec = spec_from_config(compose_eval([f"out_dir={out}", "suite=town", "routes=[r00,r05]", "repeats=1",
                                          "drivers=[dwa]", "max_ticks=8"]))
    result = evaluate(spec, progress=False)
    rows = read_rows(out)
    assert list(rows[0])[:3] == ["scenario", "seed", "driver"]
    assert set(METRIC_KEYS) | set(TOWN_KEYS) <= set(rows[0])
    assert [(r["scenario"], r["seed"], r["driver"]) for r in rows] == [("town_r00", "0", "dwa"),
                                                                       ("town_r05", "0", "dwa")]
    for r in rows:
        assert r["error"] == "" and r["end_reason"] == "truncated", r
        rc, ip, ds = (float(r[k]) for k in ("route_completion", "infraction_penalty", "driving_score"))
        assert 0.01 < rc < 0.1 and ip == 1.0 and ds == pytest.approx(rc * ip, abs=1e-6)  # 0.8 s of a 300-800 m route
        assert rc == pytest.approx(float(r["completion_pct"]) / 100, abs=1e-5)
        assert all(r[k] == "0" for k in inf.KINDS)
    md = (out / "results.md").read_text()
    assert "| Algorithm | driving score [%] | route completion [%] | infraction penalty |" in md
    assert "| dwa |" in md and "| 2 | 1 | 2 |" in md  # 2 routes, 1 repeat, 2 episodes
    assert "Table I" not in md
    assert (out / "fig9_town.png").stat().st_size > 5000 and result["report"]["town"]["fig9"] == out / "fig9_town.png"
    assert evaluate(spec, progress=False)["rows"] == []  # the rerun finds both episodes done
    assert len(read_rows(out)) == 2


def test_the_town_columns_cannot_go_to_an_older_episodes_csv(tmp_path):
    (tmp_path / "episodes.csv").write_text("scenario,seed,driver,collisions,end_reason,error\n")
    spec = EvalSpec(scenarios=("town_r00",), drivers=("dwa",), seeds=1, out_dir=str(tmp_path), max_ticks=1)
    with pytest.raises(EvalConfigError, match=r"episodes.csv has no town column\(s\) \['collision_pedestrian'"):
        evaluate(spec, progress=False)


def test_each_repeat_of_a_route_has_its_own_lidar_noise_stream():
    draws = {(s, k): closed_loop._episode_seed_rng(s, k).random() for s in ("town_r00", "town_r01") for k in (0, 1)}
    assert len(set(draws.values())) == 4
    assert closed_loop._episode_seed_rng("town_r01", 1).random() == draws[("town_r01", 1)]


class _Spy(DriverWrapper):
    """Records the signal each observation carries."""

    def __init__(self, driver):
        super().__init__(driver)
        self.signals = []

    def act(self, obs):
        self.signals.append(obs.signal)
        return self.driver.act(obs)


class _SignReader(ReferenceDriver):
    reads_signals = True


@pytest.mark.parametrize("make, reads", [(ReferenceDriver, False), (_SignReader, True),
                                         (lambda: registry.build("dwa"), False)])
def test_only_drivers_that_read_signals_see_them(make, reads):
    spy = _Spy(make())
    with town_scenarios.build("town_r00", 0) as sc:
        run_episode(sc, spy, max_ticks=3)
    assert len(spy.signals) == 3
    if reads:
        first = spy.signals[0]
        assert first.kind in ("light", "stop") and 0.0 < first.distance_m < 800.0
    else:
        assert spy.signals == [None, None, None]


def test_observenet_control_declares_it_reads_no_signals():
    from observenet.model import ObserveNetModule

    for name in ("observenet", "no_kalman", "const_vel"):
        module = ObserveNetModule(horizon_s=2.0) if registry.get(name).needs_model else None
        driver = registry.build(name, module)
        assert driver.reads_signals is False, name
