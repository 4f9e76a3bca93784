"""The driver registry (one entry per driver name, read by the evaluation's checks and training's
ablation mapping) and the predictors the temporal planner plans on (their output shapes and
numbers)."""

import numpy as np
import pytest
import torch

from observenet import registry
from observenet.eval import closed_loop
from observenet.eval.closed_loop import EvalConfigError, EvalSpec
from observenet.memory import AugmentedMemory
from observenet.model import ObserveNetModule
from observenet.perception import GridSpec
from observenet.predictors import ConstantVelocity, GroundTruthFuture, NetworkPredictor, Prediction, Predictor, Union
from sim_pybullet import scenarios
from sim_pybullet.runner import Driver

SPEC = GridSpec()


@pytest.fixture(scope="module")
def module():
    torch.manual_seed(0)
    return ObserveNetModule(horizon_s=2.0).eval()


def filled_memory(grid_at, state=(0.0, 0.0, 0.0, 0.0), tau_i=5, frame_dt_s=0.5, t0_s=0.0):
    """An AugmentedMemory fed ``tau_i`` frames of ticks, ``grid_at(tick)`` each."""
    memory = AugmentedMemory(tau_i, frame_dt_s)
    for i in range((tau_i - 1) * memory.stride + 1):
        memory.push(t0_s + 0.1 * i, grid_at(i), list(state))
    assert memory.ready
    return memory


# -- the registry --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lbc_checkpoints(tmp_path_factory) -> dict[str, str]:
    """Untrained LBC teacher and student checkpoints, as Lightning writes them."""
    import lightning as L

    from observenet.lbc.system import LBCModule

    out = {}
    for role in ("teacher", "student"):
        m = LBCModule(role=role)
        path = tmp_path_factory.mktemp("lbc") / f"{role}.ckpt"
        torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams),
                    "pytorch-lightning_version": L.__version__}, path)
        out[role] = str(path)
    return out


@pytest.fixture(scope="module")
def wor_checkpoint(tmp_path_factory) -> str:
    """An untrained World on Rails policy checkpoint, as Lightning writes it."""
    import lightning as L

    from observenet.wor.config import DRIVER_BACKUP
    from observenet.wor.policy import WORPolicyModule

    m = WORPolicyModule(actions=DRIVER_BACKUP.actions().tolist())
    path = tmp_path_factory.mktemp("wor") / "policy.ckpt"
    torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams),
                "pytorch-lightning_version": L.__version__}, path)
    return str(path)


def test_every_registered_name_builds_its_driver(module, lbc_checkpoints, wor_checkpoint):
    assert registry.names() == ("dwa", "observenet", "no_kalman", "observenet_union", "observenet_tracked",
                                "next_state_only",
                                "const_vel", "tracked_cv", "oracle_cv", "oracle", "lbc", "lbc_pid", "lbc_teacher", "wor_values",
                                "wor", "reference")
    options = registry.DriverOptions(ckpt_lbc=lbc_checkpoints["student"], ckpt_lbc_teacher=lbc_checkpoints["teacher"],
                                     ckpt_wor=wor_checkpoint)
    for name in registry.names():
        entry = registry.get(name)
        driver = registry.build(name, module if entry.needs_model else None, options)
        assert isinstance(driver, Driver) and driver.name == name, name
        if name not in ("wor_values", "reference"):  # the privileged ones: no lidar, no filmed diagnostics
            assert driver.needs_lidar and hasattr(driver, "act_with_diagnostics"), name
            assert driver.nmpc.config.max_solve_time_s is None, name  # DriverOptions().real_time is False


def test_an_lbc_driver_names_its_checkpoint_key_when_it_has_the_other_role(lbc_checkpoints):
    with pytest.raises(registry.DriverError, match=r"^ckpt_lbc='.*teacher.ckpt': the checkpoint is LBC's teacher"):
        registry.build("lbc", None, registry.DriverOptions(ckpt_lbc=lbc_checkpoints["teacher"]))
    assert registry.build("lbc_pid", None, registry.DriverOptions(ckpt_lbc=lbc_checkpoints["student"])).control == "pid"


def test_the_learned_drivers_differ_only_in_their_predictor_and_options(module):
    drivers = {n: registry.build(n, module)
               for n in ("observenet", "no_kalman", "observenet_union", "observenet_tracked", "const_vel", "tracked_cv",
                         "oracle_cv", "oracle")}
    assert {type(d).__name__ for d in drivers.values()} == {"TemporalDriver"}
    assert {n: type(d.predictor).__name__ for n, d in drivers.items()} == {
        "observenet": "NetworkPredictor", "no_kalman": "NetworkPredictor", "observenet_union": "Union",
        "observenet_tracked": "Union",
        "const_vel": "ConstantVelocity", "tracked_cv": "TrackedConstantVelocity", "oracle_cv": "GroundTruthFuture",
        "oracle": "GroundTruthFuture"}
    assert drivers["observenet"].kalman and not drivers["no_kalman"].kalman
    assert {n: type(drivers[n].predictor.second).__name__ for n in ("observenet_union", "observenet_tracked")} == {
        "observenet_union": "ConstantVelocity", "observenet_tracked": "TrackedConstantVelocity"}
    assert drivers["oracle_cv"].predictor.causal and not drivers["oracle"].predictor.causal
    assert type(registry.build("next_state_only", module)).__name__ == "NextStateDriver"


def test_the_evaluation_and_training_read_the_registry():
    from observenet import training

    assert closed_loop.DRIVERS == registry.names()
    assert closed_loop.LEARNED_DRIVERS == registry.needing_model() == ("observenet", "no_kalman", "observenet_union",
                                                                          "observenet_tracked", "next_state_only")
    assert closed_loop.REFERENCE_DRIVERS == registry.taking_model_spec() == ("const_vel", "tracked_cv", "oracle_cv",
                                                                                  "oracle")
    assert training.LEARNED_DRIVER == {"none": "observenet", "no_kalman": "no_kalman",
                                       "next_state_only": "next_state_only"}
    assert training.ABLATIONS == ("none", "no_kalman", "next_state_only")
    with pytest.raises(EvalConfigError) as err:
        EvalSpec(scenarios=("overtake",), drivers=("dwa", "nope")).check()
    assert str(err.value) == f"drivers=['dwa', 'nope']: choose from {', '.join(registry.names())}"
    table = registry.markdown_table().splitlines()
    assert len(table) == 2 + len(registry.names())
    assert [r.split("|")[1].strip() for r in table[2:]] == [f"`{n}`" for n in registry.names()]


def test_an_unknown_name_fails_listing_the_names():
    with pytest.raises(registry.DriverError) as err:
        registry.build("wor_policy")
    assert str(err.value) == ("driver='wor_policy' is unknown; valid drivers: dwa, observenet, no_kalman, "
                              "observenet_union, observenet_tracked, next_state_only, const_vel, tracked_cv, oracle_cv, oracle, lbc, "
                              "lbc_pid, "
                              "lbc_teacher, wor_values, wor, reference")
    with pytest.raises(EvalConfigError, match="valid drivers: dwa, observenet"):
        closed_loop.make_driver("wor_policy")


def test_a_learned_driver_without_a_model_names_the_checkpoint():
    for name in registry.needing_model():
        with pytest.raises(EvalConfigError, match=rf"driver '{name}' needs a trained ObserveNet checkpoint \(ckpt=\)"):
            closed_loop.make_driver(name)


def test_adding_a_driver_is_one_registration(monkeypatch):
    monkeypatch.setattr(registry, "DRIVERS", dict(registry.DRIVERS))
    built = []

    @registry.register("stub", summary="a stub", takes_model_spec=True)
    def _stub(module, options):
        built.append((module, options))
        return "a driver"

    assert registry.names()[-1] == "stub" and registry.taking_model_spec()[-1] == "stub"
    options = registry.DriverOptions(horizon_s=3.0)
    assert registry.build("stub", None, options) == "a driver" and built == [(None, options)]
    with pytest.raises(ValueError, match="registered already"):
        registry.register("stub", summary="again")(_stub)
    with pytest.raises(ValueError, match="ablation 'none' has a driver already"):
        registry.register("other", summary="x", ablation="none")(_stub)


def test_weightless_drivers_take_a_given_checkpoints_history_horizon_and_grid():
    small = ObserveNetModule(horizon_s=3.0, tau_i=3, frame_dt_s=1.0, grid_size_m=51.2)
    for name in registry.taking_model_spec():
        p = registry.build(name, small).predictor
        assert (p.tau_i, p.frame_dt_s, p.k, p.horizon_s, p.grid) == (3, 1.0, 3, 3.0, small.grid), name
        assert registry.build(name, small).grid == small.grid and small.grid.cells == 64
        p = registry.build(name, small, registry.DriverOptions(horizon_s=2.0)).predictor
        assert (p.k, p.horizon_s) == (2, 2.0), name
        p = registry.build(name).predictor  # no checkpoint: the defaults
        assert (p.tau_i, p.frame_dt_s, p.k, p.grid) == (5, 0.5, 10, SPEC), name


# -- the predictors ------------------------------------------------------------------------------

def test_network_predictor_gives_grids_and_states_of_its_horizon(module):
    p = NetworkPredictor(module)
    assert isinstance(p, Predictor)
    assert (p.name, p.tau_i, p.frame_dt_s, p.k, p.horizon_s, p.grid) == ("observenet", 5, 0.5, 4, 2.0, module.grid)
    p.reset(None)  # nothing to read from the scenario
    grid = np.zeros(SPEC.shape, np.uint8)
    grid[60:63, 40:45] = 1
    out = p.predict(filled_memory(lambda i: grid, (0.0, 0.0, 5.0, 0.0)), np.array([[0.0, 0.0], [100.0, 0.0]]))
    assert isinstance(out, Prediction)
    assert out.grids.shape == (4, 128, 128) and out.grids.dtype == np.float32
    assert out.states.shape == (4, 4) and out.states.dtype == np.float32
    assert float(out.grids.min()) >= 0.0 and float(out.grids.max()) <= 1.0 and np.isfinite(out.states).all()


def test_network_predictor_of_a_next_state_network_gives_one_state_and_no_grids():
    torch.manual_seed(0)
    p = NetworkPredictor(ObserveNetModule(next_state_only=True).eval())
    assert p.k == 1
    grids, states = p.predict(filled_memory(lambda i: np.zeros(SPEC.shape, np.uint8)), np.zeros((2, 2)))
    assert grids is None and states.shape == (1, 4)


def test_constant_velocity_moves_a_seen_car_on_at_its_flow():
    # a 3 x 5-cell car seen 2 columns further on in each 0.5 s frame, the ego standing still:
    # its k-th predicted frame holds it 2k cells on, and nothing else
    p = ConstantVelocity(horizon_s=2.0, grid=SPEC)
    assert isinstance(p, Predictor) and (p.name, p.tau_i, p.frame_dt_s, p.k) == ("const_vel", 5, 0.5, 4)
    stride = 5

    def grid_at(i):
        grid = np.zeros(SPEC.shape, np.uint8)
        shift = 2 * (i // stride)  # cells per frame, constant within a frame's ticks
        grid[60:63, 40 + shift:45 + shift] = 1
        return grid

    grids, states = p.predict(filled_memory(grid_at), np.zeros((2, 2)))
    assert states is None and grids.shape == (4,) + SPEC.shape and grids.dtype == np.float32
    last = 40 + 2 * (20 // stride)
    for k in range(1, 5):
        expect = np.zeros(SPEC.shape, np.float32)
        expect[60:63, last + 2 * k:last + 5 + 2 * k] = 1
        assert np.array_equal(grids[k - 1], expect), k


def test_the_union_is_the_cell_wise_maximum_and_keeps_the_first_predictors_states(module):
    # a car moving 2 cells a frame: the flow carries it on; the union holds every cell of the
    # flow's frames at least at the flow's value and the network's at least at the network's
    net, cv = NetworkPredictor(module), ConstantVelocity(horizon_s=2.0, grid=module.grid)
    union = Union(net, cv, name="observenet_union")
    assert isinstance(union, Predictor) and (union.tau_i, union.frame_dt_s, union.k) == (5, 0.5, 4)

    def grid_at(i):
        grid = np.zeros(SPEC.shape, np.uint8)
        grid[60:63, 40 + 2 * (i // 5):45 + 2 * (i // 5)] = 1
        return grid

    memory, route = filled_memory(grid_at, (0.0, 0.0, 5.0, 0.0)), np.array([[0.0, 0.0], [100.0, 0.0]])
    got, a, b = union.predict(memory, route), net.predict(memory, route), cv.predict(memory, route)
    assert np.array_equal(got.grids, np.maximum(a.grids, b.grids)) and np.array_equal(got.states, a.states)
    assert (got.grids[b.grids == 1] == 1).all() and b.grids.sum() == 4 * 15  # the car, 15 cells a frame
    with pytest.raises(ValueError, match="must share tau_i, frame_dt_s, k and grid"):
        Union(net, ConstantVelocity(horizon_s=5.0, grid=module.grid))


def test_constant_velocity_names_the_flows_it_takes():
    with pytest.raises(ValueError, match="flow='nope'; choose from farneback"):
        ConstantVelocity(flow="nope")


def test_ground_truth_future_draws_the_leader_and_the_causal_one_carries_it_on():
    # overtake, seed 0, at t = 0: the slow leader 25 m ahead in the ego's lane is the only car on
    # the grid (the oncoming one is 102 m ahead)
    with scenarios.build("overtake", 0) as sc:
        ego, lead = sc.ego.state(), sc.traffic[0].vehicle.state()
        memory = filled_memory(lambda i: np.zeros(SPEC.shape, np.uint8), (ego.x_m, ego.y_m, ego.v_mps, ego.phi_rad),
                               t0_s=-2.0)
        oracle, causal = GroundTruthFuture(horizon_s=2.0), GroundTruthFuture(horizon_s=2.0, causal=True)
        assert (oracle.name, causal.name, oracle.k) == ("oracle", "oracle_cv", 4)
        with pytest.raises(RuntimeError, match="reset"):
            oracle.predict(memory, sc.route.points)
        out = {}
        for p in (oracle, causal):
            assert isinstance(p, Predictor)
            p.reset(sc)
            out[p.name] = p.predict(memory, sc.route.points)
    for name, (grids, states) in out.items():
        assert states is None and grids.shape == (4, 128, 128) and grids.dtype == np.float32, name
        assert set(np.unique(grids)) == {0.0, 1.0}, name
        rows, cols = zip(*(np.nonzero(g) for g in grids))
        assert all(abs(c.mean() - 63.5) < 0.6 for c in cols), name  # dead ahead, in the ego's lane
        x_m = SPEC.cell_to_xy([r.mean() for r in rows], [63.5] * 4)[:, 0]  # the body's centre row, ahead
        assert 20.0 < x_m[0] < 30.0 and np.all(np.diff(x_m) > 0), name
    # constant velocity: the same body every frame, 0.5 s * v on per frame (to a cell)
    grids = out["oracle_cv"].grids
    assert len({int(g.sum()) for g in grids}) == 1
    rows0, rows3 = np.nonzero(grids[0])[0], np.nonzero(grids[3])[0]
    assert abs((rows0.mean() - rows3.mean()) * SPEC.resolution_m - 3 * 0.5 * lead.v_mps) <= SPEC.resolution_m
