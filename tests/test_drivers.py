"""The closed-loop drivers in the PyBullet world: DWA + NMPC, ObserveNet Control (with an
untrained network: the pipeline, not its skill), the next-state ablation, the constant-velocity
baseline and the oracle, each tick's diagnostics returned as a value."""

import math

import numpy as np
import pytest

from observenet.control import NMPCConfig
from observenet.data.generate import perception_ray_region
from observenet.drivers import (DWADriver, TemporalDriver, TickDiagnostics, const_vel_driver, observenet_driver,
                                oracle_driver, path_in_ego_frame)
from observenet.model import ObserveNetModule
from observenet.perception import PerceptionConfig
from sim_pybullet import scenarios
from sim_pybullet.lidar import LidarConfig
from sim_pybullet.runner import run_episode
from sim_pybullet.scenarios.base import empty_road

# NMPC bounded by iterations only: its 50 ms wall limit turns slow solves on a loaded machine into
# fallbacks (what the evaluation does too, unless real_time=true).
UNTIMED = {"nmpc": NMPCConfig(max_solve_time_s=None)}

LIDAR = LidarConfig(region=perception_ray_region(PerceptionConfig()))


class Recorder:
    """A Driver around ``driver`` that keeps each tick's ``TickDiagnostics`` in ``ticks``."""

    def __init__(self, driver):
        self.driver, self.ticks = driver, []
        self.name, self.needs_lidar = driver.name, driver.needs_lidar

    def reset(self, scenario):
        self.driver.reset(scenario)
        self.ticks.clear()

    def act(self, obs):
        command, diagnostics = self.driver.act_with_diagnostics(obs)
        self.ticks.append(diagnostics)
        return command


def drive(scenario, driver, ticks):
    """(log, its arrays, the diagnostics of every tick)."""
    rec = Recorder(driver)
    with scenario as sc:
        log = run_episode(sc, rec, lidar_config=LIDAR, lidar_rng=np.random.default_rng(0), max_ticks=ticks)
        return log, log.arrays(), rec.ticks


def assert_commands_within_limits(arrays, driver):
    lim = driver.limits
    v_cmd, delta_cmd = arrays["command"].T
    assert np.all(v_cmd >= lim.min_speed_mps - 1e-9) and np.all(v_cmd <= lim.max_speed_mps + 1e-9)
    assert np.all(np.abs(delta_cmd) <= lim.max_steer_rad + 1e-9)


@pytest.mark.slow
def test_dwa_driver_follows_an_empty_road():
    driver = DWADriver(**UNTIMED)
    log, a, ticks = drive(empty_road(episode_s=10.0), driver, 100)
    assert log.collisions == 0 and log.end_reason in ("truncated", "timeout", "route_completed")
    # the straight road runs along +x and the ego starts on its lane centre: it stays there
    x, y, v = a["ego"][:, 0], a["ego"][:, 1], a["ego"][:, 2]  # EgoState: x, y, v, phi, yaw rate
    assert np.max(np.abs(y - y[0])) < 0.3
    assert np.all(np.abs(v[10:60] - 10.0) < 1.0) and x[-1] > 90.0  # the reference speed
    assert_commands_within_limits(a, driver)
    assert driver.stats.counters.get("nmpc_fallbacks", 0) == 0
    assert len(ticks) == 100 and {t.phase for t in ticks} == {"dwa"}
    last = ticks[-1]
    assert isinstance(last, TickDiagnostics) and last.grid.shape == driver.grid.shape and last.prediction is None
    assert last.candidates.ndim == 3 and last.candidates.shape[2] == 4 and last.path.shape[1] == 2
    # the plan is the chosen one of the candidates
    gap = np.abs(last.candidates[:, :, :2] - last.plan.states[None, :, :2]).max(axis=(1, 2))
    assert gap.min() < 1e-9


def test_act_is_act_with_diagnostics_without_them():
    a, b = DWADriver(**UNTIMED), DWADriver(**UNTIMED)
    la, _, _ = drive(empty_road(episode_s=3.0), a, 15)
    with empty_road(episode_s=3.0) as sc:
        lb = run_episode(sc, b, lidar_config=LIDAR, lidar_rng=np.random.default_rng(0), max_ticks=15)
    assert np.array_equal(np.asarray(la.command), np.asarray(lb.command))
    assert not any(k.startswith("last_") for k in vars(a))  # diagnostics are values, not kept state


def test_path_in_ego_frame_starts_at_the_ego():
    with empty_road() as sc:
        ego = sc.ego.state()
        path = path_in_ego_frame(sc.route, ego)
    assert np.min(np.hypot(*path.T)) < 2.0  # the route passes under the ego
    assert path[-1, 0] > 50.0 and np.all(np.abs(path[:, 1]) < 0.5)  # straight ahead


def test_the_warm_up_waits_behind_a_slow_car_in_its_lane_with_the_warm_up_kerb():
    """Overtake seed 0: a slow leader 24 m ahead at the start. The warm-up's plain DWA (the
    history not yet full, 2 s) dodges it into the oncoming lane, where the oncoming car later
    hits the ego; with ``warmup_left_kerb_m`` 2.34 the body's left edge stays within 0.59 m past
    the centre line, and the ego stays in its lane and brakes behind the leader."""
    from observenet.planning.temporal import TemporalConfig

    ends = {}
    for kerb in (None, 2.34):
        driver = const_vel_driver(temporal=TemporalConfig(warmup_left_kerb_m=kerb), **UNTIMED)
        scenario = scenarios.build("overtake", 0)
        log, a, ticks = drive(scenario, driver, 20)
        assert [t.phase for t in ticks] == ["warmup"] * 20
        left_edge = scenario.route.signed_distances(a["ego"][:, :2]) + 0.5 * driver.limits.width_m
        ends[kerb] = (left_edge.max(), a["ego"][-1, 2])
    assert ends[None][0] > 2.44  # across the kerb, the body's edge in the oncoming lane (2.49 m)
    assert ends[2.34][0] < 1.75  # its own lane: the edge inside the centre line (1.32 m)
    assert ends[2.34][1] < ends[None][1] - 2.0  # braking behind the leader (3.7 against 6.5 m/s)


def test_observenet_driver_runs_the_whole_pipeline_with_an_untrained_network():
    driver = observenet_driver(ObserveNetModule(horizon_s=2.0), **UNTIMED)
    assert isinstance(driver, TemporalDriver) and driver.name == "observenet" and driver.kalman
    log, a, ticks = drive(scenarios.build("overtake", 0), driver, 40)
    s = driver.stats
    assert s.counters["warmup_ticks"] == 20  # (tau_i - 1) * frame_dt_s of history first
    for stage in ("perception", "predict", "ekf", "temporal", "profile", "nmpc", "tick"):
        assert len(s.stage_ms[stage]) > 0, stage
    assert len(s.stage_ms["predict"]) == 20
    assert [t.phase for t in ticks] == ["warmup"] * 20 + ["temporal"] * 20
    assert all(t.prediction is None for t in ticks[:20])
    grids, states = ticks[-1].prediction
    assert grids.shape == (4, 128, 128) and states.shape == (4, 4)
    assert ticks[-1].candidates.shape[2] == 4 and ticks[-1].grid.shape == (128, 128)
    assert_commands_within_limits(a, driver)


def _spy_on_predict(module) -> list[dict]:
    """The keyword arguments of each ``module.predict`` call, in a list that fills as it runs."""
    calls, real = [], module.predict

    def predict(memory, route, **kw):
        calls.append(kw)
        return real(memory, route, **kw)

    module.predict = predict
    return calls


@pytest.mark.parametrize("flow, backend", [(None, "torch"), ("dis", "torch"),
                                           pytest.param(None, "onnxruntime", marks=pytest.mark.slow)])
def test_observenet_driver_passes_its_prior_flow_and_backend_to_predict(flow, backend):
    module = ObserveNetModule(horizon_s=2.0)
    calls = _spy_on_predict(module)
    driver = observenet_driver(module, predict_prior_flow=flow, predict_backend=backend, **UNTIMED)
    assert (module._onnx is not None) == (backend == "onnxruntime")  # exported before the first tick
    _, _, ticks = drive(scenarios.build("overtake", 0), driver, 21)
    want = {"precision": "32"}
    if flow is not None:
        want["prior_flow"] = flow
    if backend != "torch":
        want["backend"] = backend
    assert calls == [want]
    assert ticks[-1].prediction.grids.shape == (4, 128, 128)


def test_the_prior_gap_reaches_predict_and_const_vel_takes_its_models():
    """predict_prior_gap_s reaches ObserveNetModule.predict; const_vel's gap is the option's,
    else its model's (the network's own prior), else none."""
    from observenet.eval.closed_loop import make_driver

    module = ObserveNetModule(horizon_s=2.0)
    calls = _spy_on_predict(module)
    driver = observenet_driver(module, predict_prior_gap_s=0.2, **UNTIMED)
    drive(scenarios.build("overtake", 0), driver, 21)
    assert calls == [{"precision": "32", "prior_gap_s": 0.2}]
    gap_model = ObserveNetModule(horizon_s=2.0, prior_gap_s=0.3)
    assert make_driver("const_vel", ObserveNetModule(horizon_s=2.0)).predictor.prior_gap_s is None
    assert make_driver("const_vel", gap_model).predictor.prior_gap_s == 0.3
    assert make_driver("const_vel", gap_model, predict_prior_gap_s=0.2).predictor.prior_gap_s == 0.2


def test_the_closed_loop_memory_holds_the_ticks_between_frames_for_a_short_gap_prior():
    """The driver's history refills its AugmentedMemory with every tick, so the frame 0.2 s
    before the newest is there (recent_in) and a const_vel driver with prior_gap_s=0.2 takes
    its flow over 0.2 s, not over the 0.5 s between frames: its prediction at the tick equals
    motion_prior's with the gap (a memory of the frames alone has no recent_in, and the prior
    falls back to the two newest frames without a word)."""
    from observenet.drivers import _History
    from observenet.memory import motion_prior
    from observenet.perception import GridSpec

    spec = GridSpec()
    history = _History(tau_i=5, frame_dt_s=0.5)
    for i in range(21):  # 0.0 .. 2.0 s standing still, a marker cell moving a row a tick
        g = np.zeros(spec.shape, np.uint8)
        g[10 + i, 20] = 1
        memory = history.push(0.1 * i, g, np.zeros(4))
    assert memory is not None and memory.ready
    assert memory.frames()[2].tolist() == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0])
    recent = memory.recent_in(2, spec)  # the tick at 1.8 s
    assert recent is not None and np.argwhere(recent).tolist() == [[28, 20]]

    driver = const_vel_driver(prior_gap_s=0.2, **UNTIMED)
    _, _, ticks = drive(scenarios.build("opposite", 0), driver, 21)
    held = driver.history.memory_
    assert held.recent_in(2, driver.grid) is not None
    frames = held.frames_in(spec=driver.grid)
    np.testing.assert_array_equal(ticks[-1].prediction.grids,
                                  motion_prior(held, frames, driver.predictor.k, "farneback", 0.2, driver.grid))


@pytest.mark.parametrize("keep", [True, False])
def test_observenet_driver_keeps_freed_memory_unless_told_not_to(monkeypatch, keep):
    import observenet.drivers as drivers

    calls = []
    monkeypatch.setattr(drivers, "_keep_freed_memory", lambda: calls.append(1) or True)
    observenet_driver(ObserveNetModule(horizon_s=2.0), keep_freed_memory=keep, **UNTIMED)
    assert calls == ([1] if keep else [])


def test_no_kalman_ablation_skips_the_ekf():
    driver = observenet_driver(ObserveNetModule(horizon_s=2.0), kalman=False, **UNTIMED)
    drive(scenarios.build("overtake", 0), driver, 25)
    assert driver.name == "no_kalman" and "ekf" not in driver.stats.stage_ms
    assert len(driver.stats.stage_ms["temporal"]) == 5


def test_next_state_driver_tracks_the_predicted_next_state():
    driver = observenet_driver(ObserveNetModule(next_state_only=True), next_state_only=True, **UNTIMED)
    assert driver.name == "next_state_only"
    log, a, ticks = drive(scenarios.build("overtake", 0), driver, 25)
    assert len(driver.stats.stage_ms["predict"]) == 5 and "temporal" not in driver.stats.stage_ms
    last = ticks[-1]
    assert last.phase == "next_state" and last.candidates is None and last.prediction.grids is None
    assert last.plan.t_s.tolist() == [0.0, 0.5]
    assert np.array_equal(last.plan.states[1], np.asarray(last.prediction.states[0], np.float64))
    assert_commands_within_limits(a, driver)


@pytest.mark.slow
def test_oracle_drives_the_overtake_without_collision():
    # Known limitation: with the DWA's default weights (passing costs more path deviation than
    # following costs speed) the oracle lets the oncoming car by and then, in 18 of seeds 0-19,
    # follows the leader instead of passing it (82-100 % of the route, no collision in any).
    driver = oracle_driver(**UNTIMED)
    log, a, _ = drive(scenarios.build("overtake", 2), driver, 600)
    assert log.collisions == 0 and log.static_collisions == 0
    assert math.isfinite(log.min_gap_m) and log.min_gap_m > 0.5
    assert log.completion > 0.85


def test_constant_velocity_driver_plans_on_its_predictions_without_ekf():
    driver = const_vel_driver(horizon_s=2.0, **UNTIMED)
    log, a, ticks = drive(scenarios.build("overtake", 0), driver, 25)
    assert driver.name == "const_vel" and log.collisions == 0
    assert len(driver.stats.stage_ms["predict"]) == 5 and len(driver.stats.stage_ms["temporal"]) == 5
    assert "ekf" not in driver.stats.stage_ms  # no predicted states to smooth
    assert ticks[-1].prediction.grids.shape == (4, 128, 128) and ticks[-1].prediction.states is None
    assert_commands_within_limits(a, driver)


@pytest.mark.slow
def test_causal_oracle_sees_only_the_traffic_in_view_and_carries_it_on_straight():
    # opposite, seed 0, at 7.8 s: the oncoming car is ~75 m ahead, beyond the grid's 51 m (the
    # grids are in the ego frame of now); the oracle draws where it will be in 5 s, 35 m ahead,
    # the causal one nothing until it is in view
    oracle, causal = oracle_driver(horizon_s=5.0, **UNTIMED), oracle_driver(causal=True, horizon_s=5.0, **UNTIMED)
    _, _, seen = drive(scenarios.build("opposite", 0), oracle, 78)  # closing at ~18 m/s
    _, _, causal_seen = drive(scenarios.build("opposite", 0), causal, 95)
    drawn = [t.prediction is not None and bool(t.prediction.grids.any()) for t in causal_seen]
    assert causal.name == "oracle_cv" and oracle.name == "oracle"
    assert seen[-1].prediction.grids[-1].any() and not any(drawn[:78])
    # by 9.5 s the car is in view, carried on at constant velocity: frame k+4 is frame k moved 2 s on
    grids = causal_seen[-1].prediction.grids
    assert grids[0].any(), "the oncoming car is in view by 9.5 s"
    rows0, cols0 = np.nonzero(grids[0])
    rows4, cols4 = np.nonzero(grids[4])
    shift = np.array([rows4.mean() - rows0.mean(), cols4.mean() - cols0.mean()])
    assert 3.0 < np.hypot(*shift) * causal.grid.resolution_m < 4 * 12.0 * 0.5 + 1.0  # 4 frames at <= 12 m/s


def replay_window(driver, name: str):
    """Replay a recorded window (tests/data/) into ``driver``: its grids in place of the lidar,
    its ego states, steering, route and reference speed tick by tick. Returns the last tick's
    diagnostics and the recording."""
    from pathlib import Path

    from sim_pybullet.route import Route
    from sim_pybullet.runner import Observation
    from sim_pybullet.state import EgoState

    rec = np.load(Path(__file__).parent / "data" / name)
    feed = iter(np.unpackbits(rec["grids"], axis=-1, count=int(rec["cells"])))
    driver.perceive = lambda obs: next(feed)
    route = Route(rec["route_xy"])
    for t, (x, y, v, phi), steer in zip(rec["t_s"], rec["states"], rec["steering_rad"]):
        _, diag = driver.act_with_diagnostics(Observation(float(t), EgoState(x, y, v, phi), float(steer), route,
                                                          float(rec["ref_speed_mps"]), None))
    return diag, rec


def test_the_plan_keeps_clear_of_a_car_the_network_predicts_in_the_ego_path():
    """A recorded window (tests/data/record_window.py): overtake seed 0, the slow leader ahead.
    Replayed into a fresh ObserveNet Control on the shipped h5s, the network predicts the leader
    where the ego's body would be 2 s ahead at its present speed, and the chosen plan's body
    covers no cell above the planner's threshold in any predicted frame it reaches."""
    from observenet.eval.closed_loop import make_driver
    from observenet.model import ObserveNetModule
    from observenet.perception import rasterise_footprints
    from sim_pybullet.vehicle import VehicleParams

    driver = make_driver("observenet", ObserveNetModule.load("h5s"))
    diag, rec = replay_window(driver, "window_overtake_seed0.npz")
    assert diag.phase == "temporal" and diag.prediction is not None
    threshold = driver.temporal.config.predicted_occupied_threshold

    def covered(x_m, y_m, phi_rad, k):
        """The highest probability of predicted frame k inside the body at (x, y, phi)."""
        body = rasterise_footprints(VehicleParams().footprint(x_m, y_m, phi_rad)[None], np.zeros(3), driver.grid) > 0
        return float(diag.prediction.grids[k][body].max())

    v0 = float(rec["states"][-1, 2])
    assert covered(2.0 * v0, 0.0, 0.0, 3) > threshold  # the leader, predicted where the ego would be
    # the plan's body at every predicted frame it reaches covers no cell above the threshold
    frame_dt = driver.predictor.frame_dt_s
    reached = [k for k in range(driver.predictor.k) if (k + 1) * frame_dt <= diag.plan.t_s[-1] + 1e-9]
    assert len(reached) >= 4
    for k in reached:
        z = diag.plan.states[np.searchsorted(diag.plan.t_s, (k + 1) * frame_dt - 1e-9)]
        assert covered(z[0], z[1], z[3], k) <= threshold, k


def test_the_wide_gap_rule_passes_on_the_side_with_room_and_holds_it():
    """A recorded window (tests/data/record_window_opposite.py): opposite seed 13, the oncoming
    car in the ego's lane 0.4 m left of its axis. Replayed into two fresh ``tracked_cv`` drivers:
    the defaults squeeze past it on the route's chain (under 0.8 m of disc clearance for the
    last three ticks); with ``gap_clearance_m=0.8`` the first squeezed tick takes a shifted path
    with at least ``gap_gain_m`` more clearance, and the next ticks hold that shift."""
    from observenet.eval.closed_loop import make_driver

    def replay(**temporal):
        driver = make_driver("tracked_cv", temporal=temporal)
        results, plan = [], driver.temporal.plan
        driver.temporal.plan = lambda *a, **kw: results.append(plan(*a, **kw)) or results[-1]
        replay_window(driver, "window_opposite_seed13.npz")
        return results[-3:]

    default, wide = replay(), replay(gap_clearance_m=0.8)
    assert all(r.n_fallback == 0 and r.path_offset_m == 0.0 and r.clearance_m < 0.8 for r in default)
    assert wide[0].path_offset_m != 0.0 and wide[0].clearance_m >= default[0].clearance_m + 0.3
    assert all(r.n_fallback == 0 and r.path_offset_m == wide[0].path_offset_m for r in wide)
    assert all(w.clearance_m > d.clearance_m for w, d in zip(wide, default))
