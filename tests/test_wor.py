"""World on Rails: the fitted ego model (eq. 2 with learnt parameters) and the Bellman backup of
action values with the logged world on rails."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from observenet.data.privileged import box_corners
from observenet.dynamics import VehicleLimits, ackermann_step
from observenet.perception import GridSpec, rasterise_footprints
from observenet.wor.config import EgoFitConfig
from observenet.wor.ego_model import EgoModel, EgoParams, fit_ego_model, rollout_error
from observenet.wor.values import BackupConfig, alive_mask, bellman_backup

LIMITS = VehicleLimits()
DT_S = 0.25


def known_bicycle_data(truth: EgoParams, n: int = 32, t: int = 7, seed: int = 1):
    """Transitions of eq. 2 (``observenet.dynamics.ackermann_step``) under ``truth``'s speed law
    and steering gain: random steering commands and target speeds, each held for two steps."""
    rng = np.random.default_rng(seed)
    steer = np.repeat(rng.uniform(-1, 1, (n, t // 2)), 2, axis=1)[:, :t - 1]
    target = np.repeat(rng.uniform(0, 12, (n, t // 2)), 2, axis=1)[:, :t - 1]
    z = np.c_[rng.uniform(-5, 5, (n, 2)), rng.uniform(1, 10, n), rng.uniform(-np.pi, np.pi, n)]
    out = [z]
    for k in range(t - 1):
        accel = np.clip((target[:, k] - z[:, 2]) / (truth.speed_lag_s + DT_S), -truth.decel_mps2, truth.accel_mps2)
        delta = truth.steer_gain * LIMITS.max_steer_rad * steer[:, k]
        z = ackermann_step(z, accel, delta, DT_S, truth.wheelbase_m)
        out.append(z)
    return np.stack(out, 1), np.stack([steer, target], -1)


TRUTH = EgoParams(wheelbase_m=3.2, steer_gain=1.0, accel_mps2=2.0, decel_mps2=5.0, speed_lag_s=0.2)


def test_the_ego_model_step_is_eq_2_with_the_speed_law():
    model = EgoModel(TRUTH)
    states = np.array([[0.0, 0.0, 5.0, 0.3], [1.0, -2.0, 0.5, -1.0], [3.0, 4.0, 9.0, 2.0]])
    actions = np.array([[0.4, 9.0], [-1.0, 0.0], [1.5, 30.0]])  # speeds up / brakes / clipped commands
    with torch.no_grad():
        got = model(torch.as_tensor(states), torch.as_tensor(actions), DT_S).numpy()
    steer = np.clip(actions[:, 0], -1, 1)
    target = np.clip(actions[:, 1], 0, LIMITS.max_speed_mps)
    accel = np.clip((target - states[:, 2]) / (0.2 + DT_S), -5.0, 2.0)
    want = ackermann_step(states, accel, LIMITS.max_steer_rad * steer, DT_S, 3.2)
    np.testing.assert_allclose(got, want, atol=1e-12)
    # braking to 0 from a slow speed stops, never reverses, even with no lag and a long step
    with torch.no_grad():
        stop = EgoModel()(torch.tensor([0.0, 0.0, 0.5, 0.0]), torch.tensor([0.0, 0.0]), 2.0)
    assert stop[2].item() == pytest.approx(0.0, abs=1e-12)


def test_the_ego_model_fits_a_known_bicycle():
    states, actions = known_bicycle_data(TRUTH)
    nominal = rollout_error(EgoModel(), states, actions, DT_S)  # eq. 2 with the car's 2.6 m wheelbase
    fit = EgoFitConfig(steps=120, frozen=("steer_gain", "understeer_s2pm"))
    model, report = fit_ego_model(states, actions, DT_S, fit)
    fitted = report.params
    assert report.params_initial == EgoParams.nominal(LIMITS)
    assert fitted.wheelbase_m == pytest.approx(3.2, rel=0.02)
    assert fitted.accel_mps2 == pytest.approx(2.0, rel=0.05)
    assert fitted.decel_mps2 == pytest.approx(5.0, rel=0.05)
    assert fitted.speed_lag_s == pytest.approx(0.2, abs=0.03)
    assert nominal.position_m > 0.2  # the data tells the two models apart
    assert report.error_initial == nominal
    assert report.error_final.position_m < min(0.02, 0.05 * nominal.position_m)
    assert report.error_final.heading_rad < 0.05 * nominal.heading_rad
    assert report.losses[-1] < 0.05 * report.losses[0]


def test_a_free_fit_finds_the_curvature_gain():
    """With the steering gain free too, only gain / wheelbase is well determined (tan(delta) is
    nearly linear): the fit finds that ratio and the trajectories."""
    states, actions = known_bicycle_data(TRUTH, seed=2)
    _, report = fit_ego_model(states, actions, DT_S, EgoFitConfig(steps=120))
    fitted = report.params
    assert fitted.steer_gain / fitted.wheelbase_m == pytest.approx(1.0 / 3.2, rel=0.03)
    assert report.error_final.position_m < 0.1 * report.error_initial.position_m


# -- the backup ---------------------------------------------------------------------------------
SPEC = GridSpec()
REF_SPEED = 8.0
STEPS = 4
LANE_Y = 0.4  # a cell centre of the value grid below
CONFIG = BackupConfig(dt_s=0.5, stride=1, rows=(0, 96), cols=(48, 80))  # x in [-25.6, 51.2), |y| < 12.8


def straight_road(spec: GridSpec):
    """A straight road band y in [-3.6, 4.4] m (a lane each side of y = 0.4) and its route."""
    n = spec.cells
    xy = spec.cell_to_xy(*np.meshgrid(np.arange(n), np.arange(n), indexing="ij")).reshape(n, n, 2)
    road = ((xy[..., 1] >= -3.6) & (xy[..., 1] <= 4.4)).astype(np.uint8)
    return road, np.array([[-80.0, LANE_Y], [80.0, LANE_Y]])


def logged_car(spec: GridSpec, x_m: float, v_mps: float, steps: int = STEPS, dt_s: float = 0.5):
    """(steps + 1, H, W) footprints of one car in the lane, rear axle at x_m, driving at v_mps."""
    states = np.array([[x_m + v_mps * dt_s * k, LANE_Y, v_mps, 0.0] for k in range(steps + 1)])
    return np.stack([rasterise_footprints(box_corners(s[None], LIMITS), (0.0, 0.0, 0.0), spec) for s in states])


def action_index(result, steer_cmd: float, target_mps: float) -> int:
    return int(np.flatnonzero((result.actions[:, 0] == steer_cmd) & (result.actions[:, 1] == target_mps))[0])


@pytest.fixture(scope="module")
def backups():
    road, route = straight_road(SPEC)
    return {v: bellman_backup(logged_car(SPEC, 22.0, v), road, route, REF_SPEED, REF_SPEED, EgoModel(), SPEC, CONFIG)
            for v in (0.0, 3.0)}


@pytest.mark.parametrize("car_speed", [0.0, 3.0])
def test_on_free_road_the_best_action_follows_the_lane_at_the_reference_speed(backups, car_speed):
    res = backups[car_speed]
    s, k, i, j = res.nearest_state(-15.6, LANE_Y, REF_SPEED, 0.0)  # 37 m behind the car
    assert res.cell_xy_m[i, j].tolist() == pytest.approx([-15.6, LANE_Y])
    q = res.q[s, k, i, j]
    best = int(q.argmax())
    assert res.actions[best].tolist() == [0.0, REF_SPEED]
    # on the centre line at the reference speed every step earns the full reward 1
    assert float(q[best]) == pytest.approx(sum(CONFIG.discount ** t for t in range(STEPS + 1)), rel=1e-5)
    assert float(q[best]) > float(np.sort(q.numpy())[-2]) + 0.05


@pytest.mark.parametrize("car_speed, x_m", [(0.0, 8.4), (3.0, 12.4)])
def test_closing_on_the_car_the_best_action_brakes_or_swerves(backups, car_speed, x_m):
    res = backups[car_speed]
    s, k, i, j = res.nearest_state(x_m, LANE_Y, REF_SPEED, 0.0)
    q = res.q[s, k, i, j]
    steer, target = res.actions[int(q.argmax())]
    assert steer != 0.0 or target < REF_SPEED
    full_ahead = max(float(q[action_index(res, 0.0, v)]) for v in CONFIG.target_speeds_mps if v >= REF_SPEED)
    assert float(q.max()) > full_ahead + 0.1
    # the same state far from the car keeps going straight at the reference speed
    far = res.q[res.nearest_state(x_m - 24.0, LANE_Y, REF_SPEED, 0.0)]
    assert res.actions[int(far.argmax())].tolist() == [0.0, REF_SPEED]


def test_the_body_dies_on_the_car_and_off_the_road():
    road, _ = straight_road(SPEC)
    car = logged_car(SPEC, 22.0, 0.0, steps=0)
    xy = np.array([[10.0, LANE_Y], [19.0, LANE_Y], [0.0, -1.0], [0.0, -2.4], [0.0, -4.4], [22.0, -1.0],
                   [32.0, LANE_Y]])
    alive = alive_mask(xy, np.zeros(len(xy)), car, road, SPEC, LIMITS)
    # behind the car / touching its rear / its side (1.16 m from the axis) 1 m in from the road
    # cells' edge at -3.2 m / its side over that edge / its axis off the road / its side in the
    # car's / 5.5 m ahead of the car
    assert alive[0].tolist() == [True, False, True, False, False, False, True]


def test_the_ego_q_equals_the_grid_q_at_its_own_state():
    """On a grid of 127 cells the ego's origin is a cell centre: its exactly computed Q (the
    generic interpolation) and the grid's Q there (the separable lookup) agree."""
    spec = GridSpec(size_m=101.6)
    road, route = straight_road(spec)
    route[:, 1] = 0.0
    config = BackupConfig(dt_s=0.5, stride=1, rows=(0, 96), cols=(47, 80))
    res = bellman_backup(logged_car(spec, 14.0, 2.0), road, route, REF_SPEED, REF_SPEED, EgoModel(), spec, config)
    s, k, i, j = res.nearest_state(0.0, 0.0, REF_SPEED, 0.0)
    assert res.cell_xy_m[i, j].tolist() == pytest.approx([0.0, 0.0], abs=1e-12)
    np.testing.assert_allclose(res.q_ego.numpy(), res.q[s, k, i, j].numpy(), atol=1e-5)
    assert float(res.q_ego.std()) > 0.1  # the actions differ: the check is not vacuous


def test_the_backup_shapes_and_bounds():
    road, route = straight_road(SPEC)
    config = BackupConfig(dt_s=0.5, stride=2, rows=(32, 96), cols=(48, 80), n_speeds=3, n_headings=3,
                          n_steer=3, target_speeds_mps=(0.0, 8.0))
    res = bellman_backup(logged_car(SPEC, 22.0, 0.0, steps=3), road, route, REF_SPEED, 4.0, EgoModel(), SPEC, config)
    assert res.values.shape == (4, 3, 3, 32, 16)
    assert res.q.shape == (3, 3, 32, 16, 6)
    assert res.q_ego.shape == (6,) and res.actions.shape == (6, 2)
    assert res.reward.shape == (3, 3, 32, 16) and res.alive.shape == (4, 3, 32, 16)
    assert res.cell_xy_m.shape == (32, 16, 2) and res.diagnostics.alive_fraction.shape == (4,)
    torch.testing.assert_close(res.values[0], res.q.amax(-1))
    assert float(res.values.min()) >= 0.0 and float(res.values.max()) <= 1 + 0.9 + 0.81 + 0.729 + 1e-5
    assert torch.all(res.values[0][:, ~res.alive[0]] == 0)
    with pytest.raises(ValueError, match="vehicles"):
        bellman_backup(np.zeros((1, 128, 128)), road, route, REF_SPEED, 4.0, EgoModel(), SPEC, config)


def test_the_reward_follows_the_route_round_a_corner_at_the_reference_speed():
    from observenet.wor.values import route_reward

    route = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0]])  # east, then north
    xy = np.array([[10.0, 0.875], [20.5, 10.0], [20.5, 10.0], [10.0, 3.0]])
    phi = np.array([0.0, np.pi / 2, -np.pi / 2, 0.0])
    v = np.array([8.0, 4.0, 8.0, 8.0])
    r = route_reward(xy, phi, v, route, ref_speed_mps=8.0, lane_half_width_m=1.75, lane_weight=0.5)
    # half a lane off / 0.5 m off the north leg at half speed / the same facing south / off the lane
    np.testing.assert_allclose(r, [0.5 * 0.5 + 0.5, 0.5 * (1 - 0.5 / 1.75) + 0.25, 0.5, 0.5], atol=1e-12)
    assert BackupConfig().lane_half_width_m == 1.75  # half of sim_pybullet.layout.LANE_WIDTH_M


def test_bad_wor_settings_name_their_key():
    from observenet.errors import ConfigError

    with pytest.raises(ConfigError, match=r"BackupConfig\.discount=0"):
        BackupConfig(discount=0)
    with pytest.raises(ConfigError, match=r"frozen=\['mass'\].*wheelbase_m"):
        EgoFitConfig(frozen=("mass",))
    good = EgoParams.nominal().to_dict()
    assert EgoParams.from_dict(good) == EgoParams.nominal()
    with pytest.raises(ValueError, match=r"ego_params.json: missing keys \['speed_lag_s'\]"):
        EgoParams.from_dict({k: good[k] for k in good if k != "speed_lag_s"}, "ego_params.json")
    with pytest.raises(ValueError, match=r"EgoParams.wheelbase_m=0.0"):
        EgoParams(**{**good, "wheelbase_m": 0.0})


# -- the ego_model stage: random-action transitions in PyBullet and the fit ----------------------
def compose_wor(overrides):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import observenet.config  # noqa: F401  (registers the schemas)
    from sim_pybullet.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return OmegaConf.to_container(compose("wor", overrides=overrides), resolve=True)


def test_the_wor_schema_takes_its_defaults_from_the_wor_settings():
    from dataclasses import asdict

    from observenet.wor.config import TransitionSpec
    from observenet.wor.training import settings_from_config

    stage, transitions, fit = settings_from_config(compose_wor([]))
    assert (stage, transitions, fit) == ("ego_model", TransitionSpec(), EgoFitConfig())
    c = compose_wor([])
    assert set(c["transitions"]) == set(asdict(TransitionSpec())) and set(c["fit"]) == set(asdict(EgoFitConfig()))
    from observenet.errors import ConfigError
    from observenet.wor.config import VALUES_BACKUP, PolicyConfig, ValuesConfig
    from observenet.wor.training import policy_settings, values_settings

    assert values_settings(c) == (VALUES_BACKUP, ValuesConfig()) and policy_settings(c) == PolicyConfig()
    assert c["trainer"]["max_epochs"] == 20 and c["data"]["n_samples"] == 90_000
    with pytest.raises(ConfigError, match=r"^values\.train_samples=0: must be an integer >= 1"):
        values_settings(compose_wor(["values.train_samples=0"]))
    with pytest.raises(ConfigError, match=r"^backup\.BackupConfig\.stride=0"):
        values_settings(compose_wor(["backup.stride=0"]))
    with pytest.raises(ConfigError, match=r"^policy\.temperature=0"):
        policy_settings(compose_wor(["policy.temperature=0"]))


def test_the_ego_model_stage_fits_the_simulated_car_better_than_nominal_eq_2_and_resumes(tmp_path):
    """About 300 random-action transitions (6 episodes of 50 steps of 0.5 s; 2 held out)."""
    import json

    from observenet.wor.training import load_ego_params, run_ego_model, settings_from_config

    c = compose_wor(["transitions.episodes=6", "transitions.steps_per_episode=50", "fit.steps=150"])
    _, transitions, fit = settings_from_config(c)
    out, data = tmp_path / "fit", tmp_path / "transitions"
    report = run_ego_model(transitions, fit, out, transitions_dir=data, progress=False)
    assert report["cached"] is False and report["transitions_count"] == 300
    assert report["episodes"] == {"fit": 4, "held_out": 2} and report["windows"]["held_out"] == 2 * 47
    nominal, fitted = report["held_out"]["nominal"], report["held_out"]["fitted"]
    # the simulated car turns less than eq. 2 says (steering-rate limit, tyre slip): the fit finds that
    assert nominal["position_m"] > 0.8 and nominal["heading_rad"] > 0.15
    assert fitted["position_m"] < 0.95 * nominal["position_m"]
    assert fitted["heading_rad"] < 0.95 * nominal["heading_rad"]
    params = load_ego_params(out)
    assert params.to_dict() == report["params"] == json.loads((out / "ego_params.json").read_text())
    # less curvature per unit of steering command than eq. 2's 1 / 2.6 m, at 8 m/s
    assert 0.1 < params.steer_gain / (params.wheelbase_m + params.understeer_s2pm * 8.0 ** 2) < 0.8 / 2.6
    assert abs(params.decel_mps2 - 6.0) < 0.5  # the simulator's braking limit

    again = run_ego_model(transitions, fit, out, transitions_dir=data, progress=False)
    assert again["cached"] is True and again["params"] == report["params"]
    # a run killed after four episodes resumes with the fifth and records what one run records
    first = np.load(data / "episode_00004.npz")["states"]
    (data / "episode_00004.npz").unlink()
    (data / "episode_00005.npz").unlink()
    (out / "report.json").unlink()
    resumed = run_ego_model(transitions, fit, out, transitions_dir=data, progress=False)
    np.testing.assert_array_equal(np.load(data / "episode_00004.npz")["states"], first)
    assert resumed["cached"] is False and resumed["params"] == report["params"]


# -- the wor_values driver ------------------------------------------------------------------------
def stopped_car_ahead(gap_m: float = 30.0, ref_speed_mps: float = 8.0):
    """A straight two-lane road, no scenery, and a car stopped in the ego's lane ``gap_m`` ahead."""
    from sim_pybullet.layout import Road
    from sim_pybullet.scenarios.base import EGO_START_S_M, ScenarioBuilder
    from sim_pybullet.traffic import SpeedProfile

    b = ScenarioBuilder("stopped_car", 0)
    road = Road("main", (0.0, 0.0), 0.0, 150.0)
    b.layout.roads.append(road)
    b.add_agent("stopped", road.lane_route(0, s0_m=EGO_START_S_M + gap_m), SpeedProfile.constant(0.0))
    return b.build(road.lane_route(0, s1_m=120.0), ref_speed_mps, episode_s=20.0), road


def test_the_wor_values_driver_brakes_or_swerves_for_a_stopped_car_and_keeps_to_the_road():
    import time

    from observenet import registry
    from sim_pybullet.runner import run_episode

    driver = registry.build("wor_values")
    ticks, commands = [], []

    class Recorder:  # what the tick returned, and its wall time
        name, needs_lidar = driver.name, driver.needs_lidar

        def reset(self, scenario):
            driver.reset(scenario)

        def act(self, obs):
            t0 = time.perf_counter()
            command, tick = driver.act_with_values(obs)
            ticks.append((tick, (time.perf_counter() - t0) * 1e3))
            commands.append(command)
            return command

    sc, road = stopped_car_ahead()
    with sc:
        log = run_episode(sc, Recorder(), max_ticks=60)
        parked = sc.traffic[0].vehicle.state()
    ego = log.arrays()["ego"]
    assert log.end_reason == "truncated" and log.collisions == 0 and log.static_collisions == 0
    assert log.min_gap_m > 0.3
    # the body stays on the paved surface, |y| <= road.half_width_m = 5 m, all the way
    corners = box_corners(ego[:, :4], LIMITS)
    print(f"max |y|: body {np.abs(corners[..., 1]).max():.2f} m, rear axle {np.abs(ego[:, 1]).max():.2f} m")
    assert np.abs(corners[..., 1]).max() <= road.half_width_m
    stopped_behind = ego[-1, 2] < 0.5 and ego[-1, 0] < parked.x_m - 4.0
    passed = ego[-1, 0] > parked.x_m + 5.0
    assert stopped_behind or passed
    # on the free road first it keeps the lane at the reference speed: straight on, target 8 m/s
    assert commands[0].delta_rad == 0.0 and commands[0].v_mps == 8.0
    assert abs(ego[:10, 1] - ego[0, 1]).max() < 0.2
    first, _ = ticks[0]
    assert first.q.shape == (36,) and first.backup.ego_alive and first.actions[first.best].tolist() == [0.0, 8.0]
    ms = np.array([t for _, t in ticks])
    print(f"wor_values tick: median {np.median(ms):.0f} ms, p95 {np.percentile(ms, 95):.0f} ms over {len(ms)} ticks")


# -- the fitted ego model in the evaluation -------------------------------------------------------
FITTED = EgoParams(wheelbase_m=2.47, steer_gain=0.93, accel_mps2=2.81, decel_mps2=5.99, speed_lag_s=0.1,
                   understeer_s2pm=0.0154)


def test_the_evaluation_passes_the_fitted_ego_params_to_wor_values(tmp_path):
    import json

    from hydra import compose, initialize_config_dir

    from observenet.eval.closed_loop import EvalConfigError, EvalSpec, make_driver
    from observenet.evaluate import spec_from_config
    from sim_pybullet.config import CONF_DIR

    (tmp_path / "ego_params.json").write_text(json.dumps(FITTED.to_dict()))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("evaluate", overrides=["drivers=[wor_values]", f"wor_ego_params={tmp_path}", "out_dir=x"])
    spec = spec_from_config(cfg)
    assert spec.wor_ego_params == str(tmp_path)
    spec.check()
    driver = make_driver("wor_values", wor_ego_params=spec.wor_ego_params)
    assert driver.model.params() == FITTED
    assert make_driver("wor_values").model.params() == EgoParams.nominal()  # null: nominal eq. 2
    with pytest.raises(EvalConfigError, match=r"^wor_ego_params='nope/ego_params.json': nope/ego_params.json: no such file"):
        EvalSpec(scenarios=("overtake",), drivers=("wor_values",), wor_ego_params="nope/ego_params.json").check()
    (tmp_path / "bad.json").write_text(json.dumps({"wheelbase_m": 2.5}))
    with pytest.raises(EvalConfigError, match=r"^wor_ego_params='.*bad.json': .*bad.json: missing keys \['accel_mps2'"):
        EvalSpec(scenarios=("overtake",), drivers=("wor_values",), wor_ego_params=str(tmp_path / "bad.json")).check()


# -- the values stage on a tiny format-2 dataset ---------------------------------------------------
VALUES_OVERRIDES = ["values.train_samples=6", "values.val_samples=3", "values.shard_samples=4", "progress_bar=false"]


@pytest.fixture(scope="module")
def rails_dataset(tmp_path_factory):
    """Three episodes of 6 s (one per shard: 1 train, 1 val, 1 test), format 2: 20 windows each
    with 2 s of history and 2 s ahead."""
    from observenet.data.generate import GenerationSpec, generate

    root = tmp_path_factory.mktemp("railsds")
    assert generate(GenerationSpec(("overtake", "side_cutoff_left"), 180, 60, 3), root, workers=1,
                    progress=False)["complete"]
    return root


def test_a_rails_sample_draws_what_the_privileged_view_draws(rails_dataset):
    from observenet.wor.labels import open_windows, rails_sample

    c = compose_wor([f"data.data_dir={rails_dataset}"])
    splits, _ = open_windows(c["data"], tau_i=5, frame_dt_s=0.5, steps=4, with_privileged=True)
    windows = splits["train"]
    assert len(windows) == 20
    s = rails_sample(windows, 7, steps=4)
    bev = windows.privileged(7)
    assert s.vehicles.shape == (5, 128, 128) and s.road.shape == (128, 128)
    np.testing.assert_array_equal(s.vehicles[0] > 0, bev[2] > 0)  # the footprints now
    np.testing.assert_array_equal(s.road > 0, bev[0] > 0)
    assert s.vehicles.sum() > 0 and not np.array_equal(s.vehicles[0], s.vehicles[4])  # the traffic moves
    e = windows.logged_scene(7, [0]).episode
    assert s.ref_speed_mps == pytest.approx(e["info"]["ego_speed_mps"])
    assert s.ego_speed_mps == pytest.approx(float(windows[7]["past_states"][-1, 2]), abs=1e-5)
    assert np.hypot(*s.route_xy_m.T).min() < 3.5  # within a lane of its route (the expert may be passing)


def test_the_values_stage_labels_a_subset_caches_and_resumes(rails_dataset, tmp_path):
    from observenet.wor.config import VALUES_BACKUP
    from observenet.wor.labels import load_values, run_values, shard_file
    from observenet.wor.training import values_settings

    c = compose_wor(["stage=values", f"data.data_dir={rails_dataset}", *VALUES_OVERRIDES])
    backup, values = values_settings(c)
    assert backup == VALUES_BACKUP and backup.stride == 2 and len(backup.actions()) == 36  # the driver's, at 1.6 m
    out = tmp_path / "values"
    report = run_values(c["data"], backup, values, tau_i=5, frame_dt_s=0.5, out_dir=out, progress=False)
    print(f"cost per sample {report['cost_s_per_sample'] * 1e3:.0f} ms "
          f"(backup {report['backup_s_per_sample'] * 1e3:.0f} ms)")
    assert report["cached"] is False and report["samples"] == 9 and 0 < report["cost_s_per_sample"] < 5
    logged = load_values(out)
    assert logged.q.shape == (9, 36) and logged.split.tolist() == [0] * 6 + [1] * 3
    assert [p.name for p in sorted(out.glob("shard_*.npz"))] == [shard_file(k) for k in range(3)]
    bound = sum(backup.discount ** t for t in range(values.steps + 1))
    assert float(logged.q.min()) >= 0 and float(logged.q.max()) <= bound + 1e-5
    # the expert is alive and on the road: its best action is worth well over a crash's 0 (1.55
    # to 2.77 of 4.1 here: it overtakes, in the other lane, where only the speed term pays)
    assert logged.ego_alive.all() and float(logged.q.max(1).min()) > 1.0
    assert np.unique(logged.item[logged.split == 0]).size == 6  # drawn without replacement
    again = run_values(c["data"], backup, values, tau_i=5, frame_dt_s=0.5, out_dir=out, progress=False)
    assert again["cached"] is True and again["digest"] == report["digest"]
    # a run killed before its last shard resumes there and computes the same values
    (out / shard_file(2)).unlink()
    (out / "report.json").unlink()
    resumed = run_values(c["data"], backup, values, tau_i=5, frame_dt_s=0.5, out_dir=out, progress=False)
    assert resumed["cached"] is False
    np.testing.assert_array_equal(load_values(out).q, logged.q)
    # other settings have another digest, and the directory of the first refuses them
    from observenet.errors import ConfigError
    from observenet.wor.config import ValuesConfig

    with pytest.raises(ConfigError, match=r"^values_dir=.*holds the values of other settings"):
        run_values(c["data"], backup, ValuesConfig(train_samples=5, val_samples=3, shard_samples=4), tau_i=5,
                   frame_dt_s=0.5, out_dir=out, progress=False)
    with pytest.raises(ConfigError, match=r"^backup.dt_s=0.25: must equal frame_dt_s=0.5"):
        run_values(c["data"], BackupConfig(dt_s=0.25), values, tau_i=5, frame_dt_s=0.5, out_dir=out, progress=False)


def test_a_coarser_backup_against_a_finer_one(rails_dataset):
    from dataclasses import replace

    from observenet.wor.config import DRIVER_BACKUP
    from observenet.wor.labels import compare_backups, open_windows

    c = compose_wor([f"data.data_dir={rails_dataset}"])
    splits, _ = open_windows(c["data"], tau_i=5, frame_dt_s=0.5, steps=4, with_privileged=True)
    items = np.array([0, 9, 18])
    fine = replace(DRIVER_BACKUP, stride=2)
    same = compare_backups(splits["train"], items, 4, EgoModel(), fine, fine)
    assert same["same_best_share"] == 1.0 and same["value_abs_diff"] == 0.0 and same["regret"] == 0.0
    coarse = replace(fine, n_headings=5, n_speeds=4)
    out = compare_backups(splits["train"], items, 4, EgoModel(), fine, coarse)
    print(out)
    assert 0.0 <= out["same_best_share"] <= 1.0 and out["q_abs_diff"] > 0.0 and out["regret"] >= 0.0
    assert out["coarse_s_per_sample"] > 0 and out["fine_s_per_sample"] > 0
    with pytest.raises(ValueError, match="the same actions"):
        compare_backups(splits["train"], items, 4, EgoModel(), fine, replace(fine, n_steer=5))


# -- the distilled policy and the wor driver -------------------------------------------------------
def test_wor_drives_the_policy_by_its_expected_steering_and_speed():
    from observenet.wor.policy import command

    actions = np.array([[-0.5, 0.0], [-0.5, 8.0], [0.0, 0.0], [0.0, 8.0], [0.5, 0.0], [0.5, 8.0]])
    steer, speed, brake = command(np.array([0.0, 0.1, 0.2, 0.5, 0.0, 0.2]), actions, 0.5)
    assert (steer, speed, brake) == pytest.approx((0.05, 6.4, 0.2))  # E[steer], E[target speed]
    steer, speed, brake = command(np.array([0.3, 0.0, 0.3, 0.1, 0.0, 0.3]), actions, 0.5)
    assert (steer, speed, brake) == pytest.approx((0.0, 0.0, 0.6))  # P(brake) > 0.5: the target is 0


def policy_batch(n: int = 8, seed: int = 0, cells: int = 32, actions: int = 6) -> dict:
    """Synthetic windows: a lidar blob in the left or right half decides which action is best."""
    g = torch.Generator().manual_seed(seed)
    side = torch.randint(0, 2, (n,), generator=g)
    past = torch.zeros(n, 5, cells, cells)
    for i in range(n):
        past[i, :, 8:12, (4 if side[i] == 0 else cells - 8):][:, :, :4] = 1.0
    q = torch.full((n, actions), 1.0)
    q[torch.arange(n), side * 3] = 2.0
    states = torch.zeros(n, 5, 4)
    states[..., 2] = 6.0
    return {"past_grids": past, "route": torch.zeros(n, cells, cells), "past_states": states, "q": q}


def test_the_policy_learns_the_value_targets_by_kl():
    from observenet.wor.policy import WORPolicyModule, distill_loss, value_targets

    torch.manual_seed(0)
    actions = [[s, v] for s in (-0.5, 0.0, 0.5) for v in (0.0, 8.0)]
    m = WORPolicyModule(actions=actions, grid_size_m=25.6, channels=(8, 8, 8), hidden=32, lr=3e-3, temperature=0.5)
    batch = policy_batch()
    logits = m(torch.cat([batch["past_grids"], batch["route"][:, None]], 1), batch["past_states"][:, -1, 2])
    assert logits.shape == (8, 6)
    p = value_targets(batch["q"], 0.5)
    assert p.sum(-1).tolist() == pytest.approx([1.0] * 8) and float(p.max()) == pytest.approx(np.e ** 2 / (np.e ** 2 + 5))
    # KL is 0 exactly at the target's logits
    assert float(distill_loss(batch["q"] / 0.5, batch["q"], 0.5)) == pytest.approx(0.0, abs=1e-6)
    opt = m.configure_optimizers()
    losses = []
    for _ in range(40):
        loss = m.training_step(batch, 0)
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"KL {losses[0]:.3f} -> {losses[-1]:.3f}")
    assert losses[-1] < 0.2 * losses[0]


def test_the_policy_stage_trains_resumes_and_its_checkpoint_drives(rails_dataset, tmp_path):
    from observenet.wor.driver import WORDriver
    from observenet.wor.labels import run_values
    from observenet.wor.policy import WORPolicyModule
    from observenet.wor.training import run_policy, values_settings
    from sim_pybullet import scenarios
    from sim_pybullet.runner import run_episode

    common = [f"data.data_dir={rails_dataset}", *VALUES_OVERRIDES, "policy.channels=[8,8,8,8,8]", "policy.hidden=16",
              "data.batch_size=3", "callbacks.progress_bar=false", "trainer.log_every_n_steps=1"]
    c = compose_wor(["stage=values", *common, f"out_dir={tmp_path / 'values'}"])
    run_values(c["data"], *values_settings(c), tau_i=5, frame_dt_s=0.5, out_dir=tmp_path / "values", progress=False)
    run = tmp_path / "run"
    c = compose_wor(["stage=policy", *common, f"values_dir={tmp_path / 'values'}", "trainer.max_epochs=2",
                     f"run_dir={run}"])
    out = run_policy(c)
    assert out["global_step"] == 4 and np.isfinite(out["fit"]["val/loss"])  # 2 epochs of 2 batches of 6 windows
    assert 0.0 <= out["fit"]["val/best_agree"] <= 1.0
    # resumed from its last checkpoint with two more epochs: it goes on from step 4
    c = compose_wor(["stage=policy", *common, f"values_dir={tmp_path / 'values'}", "trainer.max_epochs=4",
                     f"run_dir={run}", "ckpt_path=last"])
    assert run_policy(c)["global_step"] == 8
    module = WORPolicyModule.load(str(run / "checkpoints" / "last.ckpt"))
    assert module.hparams.actions == VALUES_BACKUP_ACTIONS and module.hparams.tau_i == 5
    driver = WORDriver(module)
    with scenarios.build("overtake", 0) as sc:
        log = run_episode(sc, driver, max_ticks=25)
    # 2 s of plain DWA while the history fills, then the policy each tick
    assert log.error is None and len(log.t_s) == 25 and driver.stats.counters["warmup_ticks"] == 20
    assert len(driver.stats.stage_ms["predict"]) == 5
    probs = driver.probs(np.zeros((module.hparams.tau_i + 1, module.grid.cells, module.grid.cells), np.float32), 5.0)
    assert probs.shape == (36,) and probs.sum() == pytest.approx(1.0)
    cmd = log.arrays()["command"][-1]
    assert np.all(np.isfinite(cmd)) and abs(cmd[1]) <= 0.5 * LIMITS.max_steer_rad + 1e-9  # half the range at most


VALUES_BACKUP_ACTIONS = BackupConfig(n_steer=9, max_steer_cmd=0.5).actions().tolist()


def test_the_wor_driver_without_weights_says_how_to_train_them():
    from observenet import registry
    from observenet.eval.closed_loop import EvalConfigError, EvalSpec

    with pytest.raises(EvalConfigError, match=r"^ckpt_wor='wor': no such checkpoint or shipped model .*"
                                              r"python -m observenet.wor.train stage=ego_model"):
        EvalSpec(scenarios=("overtake",), drivers=("dwa", "wor")).check()
    with pytest.raises(registry.DriverError, match=r"^ckpt_wor='nope.ckpt': .*nope.ckpt.*train one with python -m "
                                                   r"observenet.wor.train"):
        registry.build("wor", None, registry.DriverOptions(ckpt_wor="nope.ckpt"))
