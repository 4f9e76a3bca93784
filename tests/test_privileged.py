"""The dataset's privileged layer (format 2) and the privileged bird's-eye view of LBC's teacher:
what generation records, what the view draws, and that ObserveNet never reads it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from observenet.data.dataset import WindowDataset, list_episodes
from observenet.data.format import DatasetError, read_shard, shard_name, unpack_grids
from observenet.data.generate import GenerationSpec, generate
from observenet.data.privileged import PRIVILEGED_CHANNELS, box_corners, privileged_bev
from observenet.dynamics import VehicleLimits
from observenet.perception import GridSpec, rasterise_footprints

SPEC = GenerationSpec(("overtake", "multi_vehicle"), n_samples=120, samples_per_shard=60, seed=5)
GRID = GridSpec()
BODY = VehicleLimits(length_m=4.0, width_m=2.0, centre_offset_m=1.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("privds")
    assert generate(SPEC, root, workers=1, progress=False)["complete"]
    return root


def _windows(root: Path, **kw) -> WindowDataset:
    paths, refs = list_episodes(root)
    return WindowDataset(root, refs, shard_paths=paths, grid=GRID, tau_i=5, horizon_s=1.0, frame_dt_s=0.5, **kw)


def test_a_vehicle_fills_its_body_rectangle_at_its_pose():
    # 4 m x 2 m at (20, -10) in the ego frame: 8 m^2 = 12.5 cells of 0.64 m^2; the fill (the
    # oracle's, cv2.fillPoly) also takes the cells its outline crosses
    one = rasterise_footprints(box_corners(np.array([[19.0, -10.0, 5.0, 0.0]]), BODY), (0.0, 0.0, 0.0), GRID) > 0
    assert 12 <= one.sum() <= 24
    r, c = np.argwhere(one).mean(0)
    rows, cols = GRID.xy_to_cell(np.array([[20.0, -10.0]]))
    assert (rows[0], cols[0]) == pytest.approx((r, c), abs=1.0)
    # turned by 90 degrees, the body lies along y: 5 rows x 2-3 columns become 2-3 rows x 5 columns
    turned = rasterise_footprints(box_corners(np.array([[20.0, -11.0, 5.0, np.pi / 2]]), BODY), (0.0, 0.0, 0.0),
                                  GRID) > 0
    rows, cols = np.ptp(np.argwhere(one), 0) + 1, np.ptp(np.argwhere(turned), 0) + 1
    assert rows[0] > rows[1] and cols[1] > cols[0]
    nobody = privileged_bev(np.full((3, 2, 4), np.nan), BODY, np.zeros((0, 4, 2)), np.zeros((0, 2)), (0, 0, 0), GRID)
    assert not nobody.any()  # NaN rows: no vehicle; no road, no route


def test_the_view_draws_road_route_and_every_vehicle_in_the_anchor_frame():
    # a 7 m road along world x, the ego on it at x = 100 facing +x, a car 15 m ahead and a
    # second one 30 m behind; 0.5 s earlier the car ahead was 5 m further back
    road = np.array([[[0.0, -3.5], [300.0, -3.5], [300.0, 3.5], [0.0, 3.5]]])
    route = np.stack([np.linspace(0, 300, 61), np.full(61, -1.75)], 1)
    now = np.array([[115.0, -1.75, 10.0, 0.0], [70.0, 1.75, 8.0, np.pi]])
    agents = np.stack([now, now - [[5.0, 0, 0, 0], [-4.0, 0, 0, 0]], now - [[10.0, 0, 0, 0], [-8.0, 0, 0, 0]]])
    bev = privileged_bev(agents, BODY, road, route, (100.0, -1.75, 0.0), GRID)
    assert bev.shape == (len(PRIVILEGED_CHANNELS), 128, 128) and bev.dtype == np.uint8
    # the road: 7 m wide across the whole grid (102.4 m long) = 8.75 columns (and the crossed ones) x 128 rows
    assert 8 * 128 <= bev[0].sum() <= 11 * 128
    assert bev[0, :, GRID.xy_to_cell(np.array([[0.0, 6.5]]))[1][0]].sum() == 0  # 6.5 m left of the ego: off the road
    # the route: one cell wide in the ego's column, everywhere on the road
    assert np.all(bev[1] <= bev[0]) and bev[1][:, 63].sum() >= 120
    # two bodies in each vehicle frame, the car ahead 5 m further back each 0.5 s earlier
    centres = []
    for ch in (2, 3, 4):
        cells = np.argwhere(bev[ch])
        assert 24 <= len(cells) <= 48  # two bodies of 12.5 cells and their outlines
        ahead = cells[cells[:, 0] < 64]
        centres.append(ahead[:, 0].mean())
    assert np.diff(centres) == pytest.approx([5.0 / 0.8, 5.0 / 0.8], abs=1.0)  # rows grow rearwards


def test_generation_records_every_other_vehicle_its_body_and_the_roads(dataset):
    from sim_pybullet import scenarios

    shard = read_shard(dataset / shard_name(0), verify=True, privileged=True)
    agents = np.asarray(shard.arrays["agents"])
    assert agents.dtype == np.float32 and agents.shape[0] == shard.meta["n_samples"] and agents.shape[2] == 4
    body = shard.meta["agent_body"]
    assert body["length_m"] > body["width_m"] > 1.0
    for e in shard.episodes:
        rows = agents[e.start:e.start + e.length]
        with scenarios.build(e.scenario, e.seed) as sc:
            m = len(sc.traffic)
            start = np.array([[a.vehicle.state().x_m, a.vehicle.state().y_m] for a in sc.traffic])
            assert len(e.roads) == len(sc.world.layout.roads)
        assert np.isfinite(rows[:, :m]).all() and np.isnan(rows[:, m:]).all()  # padded to the shard's most
        # the first sample is one 0.1 s tick after the spawn: at most 1.5 m from it
        assert np.abs(rows[0, :m, :2] - start).max() < 1.5
        # every vehicle stays on a road of the episode, moving forward along its heading
        xy = rows[:, :m, :2].reshape(-1, 2)
        on_road = np.zeros(len(xy), bool)
        for poly in np.asarray(e.roads):
            lo, hi = poly.min(0) - 1.0, poly.max(0) + 1.0
            on_road |= np.all((xy >= lo) & (xy <= hi), axis=1)
        assert on_road.all()
        step = np.diff(rows[:, :m, :2], axis=0)
        heading = np.stack([np.cos(rows[:-1, :m, 3]), np.sin(rows[:-1, :m, 3])], -1)
        assert (np.sum(step * heading, -1) > -1e-3).all()


def test_the_privileged_view_covers_the_moving_objects_the_lidar_hit(dataset):
    ds = _windows(dataset, with_privileged=True)
    covered = total = 0
    for item in range(0, len(ds), max(1, len(ds) // 12)):
        shard_i, t, _ = (int(v) for v in ds.index[item])
        hits = unpack_grids(np.asarray(ds._shard(shard_i).arrays["moving"][t]), GRID.cells).astype(bool)
        x = ds[item]
        assert x["privileged"].shape == (len(PRIVILEGED_CHANNELS), 128, 128)
        assert np.array_equal(x["privileged"][1].numpy(), x["route"].numpy())  # one route raster
        import cv2
        vehicles = cv2.dilate(x["privileged"][2].numpy().astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        covered += (hits & vehicles).sum()
        total += hits.sum()
    assert total > 50 and covered / total > 0.95


def test_observenet_never_reads_the_privileged_layer(dataset, tmp_path):
    copy = tmp_path / "no_agents"
    shutil.copytree(dataset, copy)
    for shard in sorted(copy.glob("shard_*")):
        (shard / "agents.npy").unlink()
    ds = _windows(copy)  # as ObserveNet's DataModule opens it
    item = ds[0]
    assert "privileged" not in item and set(item) == {"past_grids", "future_grids", "route", "past_states",
                                                      "future_states"}
    with pytest.raises(DatasetError, match=r"agents\.npy is missing"):
        _windows(copy, with_privileged=True)[0]


def test_a_format_1_shard_reads_without_the_layer_and_says_what_the_teacher_needs(dataset, tmp_path):
    copy = tmp_path / "v1"
    shutil.copytree(dataset / shard_name(0), copy)
    meta = json.loads((copy / "meta.json").read_text())
    meta["format_version"] = 1
    (copy / "meta.json").write_text(json.dumps(meta))
    assert "agents" not in read_shard(copy).arrays
    with pytest.raises(DatasetError, match="format version 1: it has no privileged layer"):
        read_shard(copy, privileged=True)


def test_an_observenet_training_runs_on_a_dataset_without_the_privileged_layer(tiny_dataset, tmp_path):
    from conftest import tiny_cfg

    from observenet.training import train

    copy = tmp_path / "data"
    shutil.copytree(tiny_dataset, copy)
    for shard in sorted(copy.glob("shard_*")):
        (shard / "agents.npy").unlink()
    out = train(tiny_cfg(copy, tmp_path / "run", "trainer.fast_dev_run=true", "run_test=false"))
    assert np.isfinite(out["fit"]["train/loss"])


def test_a_collided_episode_loses_its_last_second_of_windows(dataset, tmp_path):
    from observenet.data.dataset import open_splits

    copy = tmp_path / "collided"
    shutil.copytree(dataset, copy)
    meta_path = copy / shard_name(0) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["episodes"][0]["end_reason"] = "collision"
    meta_path.write_text(json.dumps(meta))
    kw = dict(grid=GRID, tau_i=5, horizon_s=1.0, frame_dt_s=0.5)
    n = {d: sum(len(v) for v in open_splits(copy, drop_before_collision_s=d, **kw).values()) for d in (0.0, 1.0, 2.5)}
    assert n[0.0] - n[1.0] == 10 and n[0.0] - n[2.5] == 25  # ticks of 0.1 s
    assert sum(len(v) for v in open_splits(dataset, drop_before_collision_s=1.0, **kw).values()) == n[0.0]


def test_on_policy_datasets_join_the_training_and_validation_splits_only(dataset):
    from observenet.data.datamodule import ObserveNetDataModule

    def splits(extra):
        dm = ObserveNetDataModule(spec=SPEC, data_dir=str(dataset), horizon_s=1.0, extra_data_dirs=extra)
        dm.setup()
        return {k: len(v) for k, v in dm.splits.items()}

    one, two = splits(()), splits((str(dataset),))
    assert two == {"train": 2 * one["train"], "val": 2 * one["val"], "test": one["test"]}


def test_the_teacher_in_the_closed_loop_sees_what_generation_recorded(dataset):
    """One featurisation path: the view the LBC teacher draws from the live scenario equals the
    one WindowDataset draws from the recorded shard, at the same tick of the same episode."""
    import types

    from observenet.lbc.driver import LBCDriver
    from observenet.lbc.system import LBCModule
    from sim_pybullet import scenarios

    ds = _windows(dataset, with_privileged=True)
    item = 0
    shard_i, t, ep = (int(v) for v in ds.index[item])
    shard = ds._shard(shard_i)
    e = shard.episodes[ep]
    want = ds.privileged(item)
    driver = LBCDriver(LBCModule(role="teacher"))
    with scenarios.build(e.scenario, e.seed) as sc:
        driver.reset(sc)
        ego = shard.arrays["states"]
        for k in range(e.start, t + 1):  # the recorded traffic, tick by tick, as the teacher would read it live
            for agent, row in zip(sc.traffic, np.asarray(shard.arrays["agents"][k])):
                agent.vehicle.state = (lambda r: lambda: types.SimpleNamespace(x_m=r[0], y_m=r[1], v_mps=r[2],
                                                                                phi_rad=r[3]))(row)
            x, y, v, phi = (float(c) for c in ego[k])
            obs = types.SimpleNamespace(ego=types.SimpleNamespace(x_m=x, y_m=y, v_mps=v, phi_rad=phi), route=sc.route)
            got = driver._image(obs, None)
    assert got is not None and np.array_equal(got[0].astype(np.uint8), want)


def test_the_teacher_sees_a_car_hidden_from_the_lidar_and_the_student_does_not():
    """The teacher cheats: a car right behind another one, in the shadow of the ego's lidar, is in
    the teacher's view (drawn from the scenario's true bodies) and not in the lidar grid, the
    student's only sight of traffic."""
    from observenet.lbc.driver import LBCDriver, student_input
    from observenet.lbc.system import LBCModule
    from sim_pybullet import scenarios
    from sim_pybullet.lidar import Lidar
    from sim_pybullet.runner import Observation
    from sim_pybullet.state import EgoState

    teacher = LBCDriver(LBCModule(role="teacher"))
    student = LBCDriver(LBCModule(role="student"))
    with scenarios.build("multi_vehicle", 0) as sc:
        e = sc.ego.state()
        ahead = lambda d: EgoState(e.x_m + d * np.cos(e.phi_rad), e.y_m + d * np.sin(e.phi_rad), 0.0, e.phi_rad)
        # the near car 14 m ahead in the ego's lane: the lidar's rings that point down end on its
        # rear or its roof (the -1 degree ring, from 0.25 m above the roof, on the roof), so none
        # reaches the car 3 m behind it; the rest of the traffic 300 m away
        spots = [ahead(14.0), ahead(14.0 + sc.ego.params.length_m + 3.0)]
        spots += [ahead(300.0 + 10 * k) for k in range(len(sc.traffic) - 2)]
        for agent, s in zip(sc.traffic, spots):
            agent.vehicle.reset(s)
        sc.world.step()
        lidar = Lidar(sc.ego)
        teacher.reset(sc)
        student.reset(sc)
        for k in range(student.history.ticks.maxlen):  # 2 s at 10 Hz: both histories fill
            obs = Observation(k * 0.1, sc.ego.state(), 0.0, sc.route, sc.ref_speed_mps, lidar.scan())
            grid = student.perceive(obs)
            view = teacher._image(obs, None)
            student_in = student_input(student.history, obs, grid, student.grid)
        assert view is not None and student_in is not None
        bev = view[0][PRIVILEGED_CHANNELS.index("vehicles")].astype(bool)
        body = sc.traffic[0].vehicle.params
        pose = (obs.ego.x_m, obs.ego.y_m, obs.ego.phi_rad)
        near, hidden = (rasterise_footprints(body.footprint(s.x_m, s.y_m, s.phi_rad), pose, GRID).astype(bool)
                        for s in (a.vehicle.state() for a in sc.traffic[:2]))
        assert bev[near].all() and bev[hidden].all()  # the teacher: both bodies
        assert grid[near].sum() >= 3 and grid[hidden].sum() == 0  # the lidar: the near car's rear, nothing behind
    newest = student_in[0][-2]  # the student's newest lidar frame, warped to the anchor (the route is last)
    assert newest[near].sum() >= 3 and newest[hidden].sum() == 0
