"""Learning by Cheating: the waypoint network's soft-argmax, the augmentation's re-projection, the
two controllers, the teacher/student training and the driver in a short closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from observenet.dynamics import VehicleLimits
from observenet.errors import ConfigError
from observenet.lbc.augment import rigid_shift
from observenet.lbc.control import circle_fit_command, waypoint_speeds, waypoint_trajectory
from observenet.lbc.network import SpatialSoftArgmax
from observenet.lbc.system import LBCModule
from observenet.perception import GridSpec
from observenet.planning.profile import SpeedProfiler

GRID = GridSpec()


def test_the_soft_argmax_of_a_peaked_heatmap_is_that_cells_centre():
    sam = SpatialSoftArgmax(GRID, 64, 64)
    logits = torch.full((1, 2, 64, 64), -30.0)
    logits[0, 0, 10, 40] = 30.0  # heatmap cell (10, 40) spans grid cells 20-21 x 80-81
    out = sam(logits)
    x = GRID.x_max_m - 21 * GRID.resolution_m  # the shared corner of the four grid cells
    y = GRID.y_max_m - 81 * GRID.resolution_m
    assert out[0, 0].tolist() == pytest.approx([x, y], abs=1e-4)
    assert out[0, 1].tolist() == pytest.approx([0.0, 0.0], abs=1e-4)  # uniform: the grid's centre


@pytest.mark.parametrize("dxy, dtheta", [((0.0, 0.0), 0.0), ((3.2, 0.0), 0.0), ((0.0, 1.6), 0.0),
                                         ((0.0, 0.0), 0.3), ((2.0, -1.0), -0.2)])
def test_the_shifted_image_and_the_re_projected_waypoint_agree(dxy, dtheta):
    p = np.array([[20.4, -7.6]])  # a cell centre
    r, c = GRID.xy_to_cell(p)
    image = torch.zeros(1, 1, 128, 128)
    image[0, 0, r[0], c[0]] = 1.0
    moved, w = rigid_shift(image, torch.tensor(p, dtype=torch.float32)[None], torch.tensor([dxy], dtype=torch.float32),
                           torch.tensor([dtheta]), GRID)
    assert moved.sum() == 1.0
    cell = np.argwhere(moved[0, 0].numpy() > 0)[0]
    r2, c2 = GRID.xy_to_cell(w[0].numpy().astype(np.float64))
    assert (r2[0], c2[0]) == tuple(cell)
    # the point seen from an ego moved by dxy and turned by dtheta: R(-dtheta) (p - dxy)
    cs, sn = math.cos(dtheta), math.sin(dtheta)
    q = p[0] - dxy
    assert w[0, 0].tolist() == pytest.approx([cs * q[0] + sn * q[1], -sn * q[0] + cs * q[1]], abs=1e-4)


def test_lbc_circle_fit_steers_onto_the_circle_of_the_waypoints():
    limits = VehicleLimits()
    radius = 40.0  # a left turn: the circle's centre at (0, 40)
    arc = np.arange(1, 6) * 4.0  # 4 m every 0.5 s: 8 m/s
    w = np.stack([radius * np.sin(arc / radius), radius * (1 - np.cos(arc / radius))], 1)
    cmd = circle_fit_command(w, 0.5, limits)
    assert cmd.delta_rad == pytest.approx(math.atan(limits.wheelbase_m / radius), rel=1e-3)
    assert cmd.v_mps == pytest.approx(8.0, rel=2e-3)
    straight = circle_fit_command(np.stack([arc, np.zeros(5)], 1), 0.5, limits)
    assert straight.delta_rad == 0.0 and straight.v_mps == pytest.approx(8.0)
    right = circle_fit_command(w * [1, -1], 0.5, limits)
    assert right.delta_rad == pytest.approx(-cmd.delta_rad)


def test_the_waypoints_become_a_trajectory_within_their_speeds():
    w = np.stack([np.arange(1, 6) * 2.0, np.zeros(5)], 1)  # 2 m per 0.5 s: 4 m/s
    assert waypoint_speeds(w, 0.5) == pytest.approx([4.0] * 5)
    plan, fallback = waypoint_trajectory(w, 0.5, 4.0, SpeedProfiler())
    assert not fallback and plan.frame == "ego"
    assert plan.xy[0].tolist() == [0.0, 0.0] and plan.xy[-1, 0] == pytest.approx(10.0)
    assert np.all(plan.v_mps <= 4.0 * 1.1 + 1e-6) and plan.v_mps[0] == pytest.approx(4.0)
    stop, _ = waypoint_trajectory(np.zeros((5, 2)) + [[0.01, 0.0]], 0.5, 0.0, SpeedProfiler())
    assert np.all(stop.v_mps <= 0.5 * 1.1 + 1e-6)  # waypoints on the spot: it stays (creeps at most)


def _batch(n: int = 8, seed: int = 0, cells: int = 32) -> dict:
    """Synthetic windows on a ``cells``-cell grid of 0.8 m: the privileged route channel is a
    line at y = b, the expert's waypoints (at 1-4 m/s, within the grid) bend towards it."""
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(n, generator=g) * 3 + 1
    lateral = (torch.rand(n, generator=g) * 2 - 1) * 6
    priv = torch.zeros(n, 5, cells, cells)
    past = torch.zeros(n, 5, cells, cells)
    route = torch.zeros(n, cells, cells)
    for i in range(n):
        col = int(cells // 2 - lateral[i] / 0.8)
        priv[i, 1, :, col] = 1.0
        route[i, :, col] = 1.0
    t = torch.arange(1, 6) * 0.5
    fut = torch.zeros(n, 5, 4)
    fut[..., 0] = speed[:, None] * t
    fut[..., 1] = lateral[:, None] * (t / 2.5)
    fut[..., 2] = speed[:, None]
    states = torch.zeros(n, 5, 4)
    states[..., 2] = speed[:, None]
    return {"privileged": priv, "past_grids": past, "route": route, "past_states": states, "future_states": fut}


def test_the_teacher_learns_the_expert_waypoints_and_supervises_the_student():
    torch.manual_seed(0)
    teacher = LBCModule(role="teacher", grid_size_m=25.6, max_shift_m=0.0, max_rotation_deg=0.0, lr=3e-3)
    batch = _batch()
    opt = teacher.configure_optimizers()
    first = None
    for _ in range(60):
        image, speed, target = teacher._targets_and_inputs(batch, augment=False)
        loss = (teacher(image, speed) - target).abs().mean()
        first = first if first is not None else float(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.35 * first  # it fits 8 windows' waypoints (an L1 of metres)
    student = LBCModule(role="student", supervision="teacher", grid_size_m=25.6)
    with pytest.raises(RuntimeError, match="set_teacher"):
        student._targets_and_inputs(batch, augment=False)
    student.set_teacher(teacher)
    assert not any(k.startswith("teacher") for k in student.state_dict())  # the teacher is not the student's
    _, _, target = student._targets_and_inputs(batch, augment=False)
    teacher.eval()
    with torch.no_grad():
        assert torch.equal(target, teacher(batch["privileged"], batch["past_states"][:, -1, 2]))
    assert student.image(batch).shape == (8, 6, 32, 32)  # the lidar history and the route, never the view


@pytest.mark.parametrize("overrides, key, allowed", [
    (["lbc.role=oracle"], "lbc.role", "choose from teacher, student"),
    (["lbc.supervision=teacher"], "lbc.supervision", "the teacher learns from the expert"),
    (["lbc.role=student", "lbc.supervision=teacher"], "lbc.teacher", "needs the teacher's checkpoint"),
    (["lbc.waypoints=0"], "lbc.waypoints", "an integer >= 1"),
    (["lbc.max_shift_m=-1"], "lbc.max_shift_m", "must be >= 0"),
    (["lbc.prior_sigma_m=0"], "lbc.prior_sigma_m", "must be > 0 m, or null"),
    (["tau_i=2"], "tau_i", "must be >= 3"),
    (["data.drop_before_collision_s=-1"], "data.drop_before_collision_s", "must be >= 0 s"),
    (["lbc.role=student", "data.on_policy_data=[d]"], "data.on_policy_data", "the teacher labels them"),
    (["lbc.role=student", "lbc.supervision=teacher", "lbc.teacher=t.ckpt", "data.on_policy_data=[/nowhere]"],
     "data.on_policy_data", "no dataset there"),
])
def test_the_lbc_config_checks_name_the_key(overrides, key, allowed):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from observenet.lbc.training import check_lbc_config
    from sim_pybullet.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("lbc", overrides=overrides), resolve=True)
    with pytest.raises(ConfigError, match=f"^{key}="):
        check_lbc_config(cfg)
    with pytest.raises(ConfigError, match=allowed):
        check_lbc_config(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("role", ["teacher", "student"])
def test_an_lbc_training_runs_on_the_tiny_dataset_and_its_checkpoint_drives(role, tiny_dataset, tmp_path):
    from conftest import as_dict

    from hydra import compose, initialize_config_dir

    from observenet.lbc.driver import LBCDriver
    from observenet.lbc.training import train_lbc
    from sim_pybullet import scenarios
    from sim_pybullet.runner import run_episode
    from sim_pybullet.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = as_dict(compose("lbc", overrides=["data=tiny", f"data.data_dir={tiny_dataset}", f"lbc.role={role}",
                                                "trainer.max_epochs=1", "trainer.limit_train_batches=2",
                                                "trainer.limit_val_batches=1", "trainer.limit_test_batches=1",
                                                "callbacks.progress_bar=false", f"run_dir={tmp_path}"]))
    out = train_lbc(cfg)
    test = out["test"]
    assert out["best_checkpoint"] and np.isfinite(test["test/expert_err_m"])
    # the card's per-waypoint errors: their mean is the mean error, and the baseline's grow with the reach
    per_step = [test[f"test/err_{k}_m"] for k in range(1, 6)]
    assert np.mean(per_step) == pytest.approx(test["test/expert_err_m"], rel=1e-4)
    assert test["test/straight_err_5_m"] >= test["test/straight_err_1_m"]
    module = LBCModule.load(out["best_checkpoint"])
    assert module.hparams.role == role
    for control in ("nmpc", "pid"):
        driver = LBCDriver(module, control=control)
        with scenarios.build("overtake", 0) as sc:
            log = run_episode(sc, driver, max_ticks=30)
        # the history fills in 2 s (the student's 5 frames) or 1 s (the teacher's traffic); then
        # the network drives (an untrained one may soon hit something: the episode ends there)
        warmup = 10 if role == "teacher" else 20
        assert log.error is None and driver.stats.counters["warmup_ticks"] == warmup
        assert len(log.t_s) > warmup and len(driver.stats.stage_ms["predict"]) == len(log.t_s) - warmup
    # through the registry, as python -m observenet.evaluate drivers=[lbc,lbc_pid] ckpt_lbc=... runs it
    from observenet.eval.closed_loop import EvalSpec, evaluate

    drivers = ("lbc_teacher",) if role == "teacher" else ("lbc", "lbc_pid")
    key = "ckpt_lbc_teacher" if role == "teacher" else "ckpt_lbc"
    rows = evaluate(EvalSpec(scenarios=("overtake",), drivers=drivers, seeds=1, max_ticks=15,
                             out_dir=str(tmp_path / "eval"), **{key: out["best_checkpoint"]}), progress=False)["rows"]
    assert [r["driver"] for r in rows] == list(drivers)
    assert all(not r.get("error") and r["model"] == out["best_checkpoint"] for r in rows), rows


def test_the_lbc_drivers_need_their_checkpoints_before_any_episode(tmp_path):
    from observenet.eval.closed_loop import EvalConfigError, EvalSpec

    with pytest.raises(EvalConfigError, match=r"ckpt_lbc='lbc_student': no such checkpoint"):
        EvalSpec(scenarios=("overtake",), drivers=("dwa", "lbc")).check()
    with pytest.raises(EvalConfigError, match=r"ckpt_lbc_teacher='nope.ckpt': no such checkpoint"):
        EvalSpec(scenarios=("overtake",), drivers=("lbc_teacher",), ckpt_lbc_teacher="nope.ckpt").check()


def test_on_policy_generation_by_the_lbc_student_needs_its_checkpoint():
    from observenet.data.generate import GenerationSpec

    with pytest.raises(ConfigError, match="ckpt=None: driver lbc needs a trained model"):
        GenerationSpec(("overtake",), 100, 50, 0, driver="lbc")


@pytest.mark.slow
def test_the_three_phases_run_end_to_end(tiny_dataset, tmp_path):
    """Teacher, student on the expert (phase 0), episodes the student drives (recorded with the
    privileged layer), and the white-box student on the union, labelled by the teacher (phases
    1 and 2): a few batches each on the tiny dataset."""
    from conftest import as_dict
    from hydra import compose, initialize_config_dir

    from observenet.data.format import read_shard, shard_name
    from observenet.data.generate import GenerationSpec, generate
    from observenet.lbc.training import train_lbc
    from sim_pybullet.config import CONF_DIR

    def run(name, *overrides):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = as_dict(compose("lbc", overrides=["data=tiny", f"data.data_dir={tiny_dataset}", "trainer.max_epochs=1",
                                                    "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
                                                    "trainer.limit_test_batches=1", "callbacks.progress_bar=false",
                                                    f"run_dir={tmp_path / name}", *overrides]))
        return train_lbc(cfg)["best_checkpoint"]

    teacher = run("teacher")
    student0 = run("student0", "lbc.role=student")
    spec = GenerationSpec(("overtake",), 60, 60, 0, driver="lbc", ckpt=student0)
    on_policy = tmp_path / "on_policy"
    assert generate(spec, on_policy, workers=1, progress=False)["complete"]
    shard = read_shard(on_policy / shard_name(0), privileged=True)
    assert shard.meta["n_samples"] == 60 and np.isfinite(np.asarray(shard.arrays["agents"])[:, 0]).all()
    student2 = run("student2", "lbc.role=student", "lbc.supervision=teacher", f"lbc.teacher={teacher}",
                   f"lbc.init_from={student0}", f"data.on_policy_data=[{on_policy}]")
    assert LBCModule.load(student2).hparams.supervision == "teacher"


def test_the_lbc_config_and_the_module_share_their_defaults():
    """LBCModelConfig (train's schema) repeats LBCModule's defaults; they must not drift apart."""
    import dataclasses
    import inspect

    from observenet.config import LBCModelConfig

    params = inspect.signature(LBCModule.__init__).parameters
    shared = [f for f in dataclasses.fields(LBCModelConfig) if f.name in params]
    assert len(shared) >= 8
    defaults = LBCModelConfig()
    for f in shared:
        value = getattr(defaults, f.name)
        assert (tuple(value) if isinstance(value, list) else value) == params[f.name].default, f.name


def test_the_straight_on_prior_starts_an_untrained_net_at_the_baseline():
    """An untrained WaypointNet with the prior predicts about straight on at the present speed;
    without it, about the grid's centre."""
    torch.manual_seed(0)
    image = torch.zeros(4, 5, 128, 128)
    speed = torch.tensor([0.0, 5.0, 10.0, 12.0])
    t = torch.arange(1, 6) * 0.5
    straight = torch.stack([speed[:, None] * t, torch.zeros(4, 5)], -1)
    with_prior = LBCModule(role="teacher").eval()
    err = (with_prior(image, speed) - straight).norm(dim=-1)
    assert err.max() < 1.0, err
    plain = LBCModule(role="teacher", prior_sigma_m=None).eval()
    assert (plain(image, speed) - straight).norm(dim=-1)[2:, -1].min() > 10.0  # 25-30 m short at 2.5 s


def test_the_near_waypoints_prior_is_narrow_so_a_logit_slope_moves_them_little():
    """A logit slope g per metre moves a Gaussian heatmap's expectation by sigma^2 g: with one 4 m
    width, 0.02 per metre moves every waypoint about 0.32 m; with the widths grown in time, the
    0.5 s waypoint (1 m wide) moves 0.02 m and the last one still 0.32 m."""
    from observenet.lbc.network import WaypointNet, WaypointNetConfig

    t = torch.arange(1, 6) * 0.5
    grows, flat = (WaypointNet(WaypointNetConfig(5, prior_sigma_grows=g)) for g in (True, False))
    assert grows.prior_sigmas_m(t).tolist() == pytest.approx([1.0, 1.6, 2.4, 3.2, 4.0])
    assert flat.prior_sigmas_m(t).tolist() == pytest.approx([4.0] * 5)
    speed = torch.tensor([10.0])
    for net, want in ((grows, [0.02, 0.051, 0.115, 0.205, 0.32]), (flat, [0.32] * 5)):
        prior = net.straight_prior(speed)
        ramp = 0.02 * net.softargmax.x[None, None, :, None].expand_as(prior)  # 0.02 per metre forward
        shift = net.softargmax(prior + ramp) - net.softargmax(prior)
        assert shift[0, :, 0].tolist() == pytest.approx(want, abs=0.01)
        assert shift[0, :, 1].abs().max() < 1e-4
