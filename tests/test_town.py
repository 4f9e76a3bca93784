"""The town: its layout, the fixed route list, traffic control, pedestrians and town cars."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pybullet as p
import pytest

from sim_pybullet.layout import LANE_WIDTH_M
from sim_pybullet.lidar import Lidar
from sim_pybullet.pedestrians import PedestrianConfig, PedestrianPath, Pedestrians, spawn_paths
from sim_pybullet.route import Polyline, PolylineBundle
from sim_pybullet.scenarios import town as town_scenarios
from sim_pybullet.signals import GREEN, LIGHT, RED, STOP, YELLOW, LightCycle
from sim_pybullet.state import EgoState
from sim_pybullet.town import (TownConfig, build_town, count_turns, load_routes, route_path,
                               routes_digest)
from sim_pybullet.town_traffic import FleetConfig, KinematicCar, TownCar, TownFleet
from sim_pybullet.vehicle import VehicleParams

# sha1 of the 40 routes' node sequences and lengths (0.1 m): the suite every machine runs
ROUTES_DIGEST = "22cb77603982b9386c24a4e6c7594d1618b3b500"
QUIET = town_scenarios.TownEpisodeConfig(fleet=FleetConfig(count=0), pedestrians=PedestrianConfig(count=0))


@pytest.fixture(scope="module")
def town():
    cfg, _ = load_routes()
    return build_town(cfg)


def node_with(town, control: int):
    """A node with ``control`` whose west and east arms exist (a straight path through it)."""
    for i in range(1, town.config.nodes_x - 1):
        for j in range(town.config.nodes_y):
            if town.control[i, j] == control:
                return i, j
    raise AssertionError(f"no node with control {control}")


# -- the town and its routes ----------------------------------------------------------------------
def test_route_list_is_fixed(town):
    cfg, specs = load_routes()
    assert cfg == TownConfig(seed=0)
    assert [s.name for s in specs] == [f"r{k:02d}" for k in range(40)]
    assert routes_digest(town, specs) == ROUTES_DIGEST
    lengths = np.array([route_path(town, s).route.length_m for s in specs])
    assert lengths.min() >= 300.0 and lengths.max() <= 800.0
    assert all(count_turns(s.nodes) >= 1 for s in specs)
    assert len({s.nodes for s in specs}) == 40


def test_town_layout_counts_and_clearances(town):
    kinds = Counter(b.kind for b in town.boxes)
    assert kinds == {"building": 472, "parked_car": 417}
    assert build_town(TownConfig(seed=1)).boxes != town.boxes
    cfg = town.config
    # Every box corner's distance to the nearest road centre line (where the road runs).
    corners = np.stack([b.corners() for b in town.boxes])  # (B, 4, 2)
    dist_h = np.min(np.abs(corners[..., 1, None] - town.ys_m), axis=-1)  # to the x roads
    dist_v = np.min(np.abs(corners[..., 0, None] - town.xs_m), axis=-1)
    nearest = np.minimum(dist_h, dist_v).min(axis=1)  # (B,)
    parked = np.array([b.kind == "parked_car" for b in town.boxes])
    # parked cars stand in the parking lane, 0.6 m clear of the driving lane
    assert nearest[parked].min() == pytest.approx(LANE_WIDTH_M + 0.6, abs=1e-6)
    assert nearest[parked].max() <= cfg.road_half_width_m + 1e-6
    # buildings stand behind the sidewalks (their ends flush with the cross street's sidewalk)
    assert nearest[~parked].min() == pytest.approx(cfg.road_half_width_m + cfg.sidewalk_m, abs=1e-6)


def test_lane_path_turns_and_stop_lines(town):
    _, specs = load_routes()
    path = route_path(town, specs[0])  # (0,1) -> (0,2) -> (1,2): north, then a right turn east
    route = path.route
    np.testing.assert_allclose(route.points[0], [LANE_WIDTH_M / 2, 120.0])  # right lane, 20 m past (0, 1)
    # first stop line: node (0, 2) at y = 200, 11 m before it, 69 m from the start
    assert path.stop_s_m[0] == pytest.approx(69.0, abs=1e-6)
    np.testing.assert_allclose(town.approaches.line_xy[path.stop_approach[0]], [1.75, 189.0])
    heading = np.rad2deg(route.heading_at(np.array([60.0, 110.0])))
    np.testing.assert_allclose(heading, [90.0, 0.0], atol=0.5)
    kappa = np.abs(route.curvature)
    assert kappa.max() == pytest.approx(1 / town.config.right_turn_radius_m, rel=0.1)
    with pytest.raises(ValueError, match="U-turn"):
        town.lane_path([(0, 1), (0, 2), (0, 1)], 20.0, 50.0)
    with pytest.raises(ValueError, match="not adjacent"):
        town.lane_path([(0, 1), (2, 1)], 20.0, 50.0)


def test_routes_file_errors_name_the_key(tmp_path):
    bad = tmp_path / "routes.yaml"
    bad.write_text("town: {seed: 0, blocks: 3}\nroutes: []\n")
    with pytest.raises(ValueError, match="town.blocks"):
        load_routes(bad)
    bad.write_text("routes:\n  - {name: a, nodes: [[0, 0], [0, 1]], speed: 3}\n")
    with pytest.raises(ValueError, match=r"routes\[0\].speed"):
        load_routes(bad)


# -- traffic control --------------------------------------------------------------------------------
def test_light_cycle_states():
    cyc = LightCycle()  # green 20, yellow 3, all-red 2: a 50 s cycle
    axes = np.array([0, 1])
    off = np.zeros(2)
    assert cyc.cycle_s == 50.0
    assert list(cyc.states(0.0, off, axes)) == [GREEN, RED]
    assert list(cyc.states(21.0, off, axes)) == [YELLOW, RED]
    assert list(cyc.states(24.0, off, axes)) == [RED, RED]  # all-red clearance
    assert list(cyc.states(25.0, off, axes)) == [RED, GREEN]
    assert list(cyc.states(46.0, off, axes)) == [RED, YELLOW]
    assert list(cyc.states(50.0, off, axes)) == [GREEN, RED]
    assert list(cyc.states(10.0, np.array([15.0, 15.0]), axes)) == [RED, GREEN]  # offset shifts the cycle
    np.testing.assert_allclose(cyc.green_left_s(5.0, off, axes), [15.0, 0.0])


def test_signal_ahead_in_the_observation(town):
    _, specs = load_routes()
    with town_scenarios.build_path(town, route_path(town, specs[0]), 0, config=QUIET) as sc:
        ego = sc.ego.state()
        sig = sc.signals.ahead(0.0, ego)
        # ego rear axle at s = 10, front bumper 3.55 m ahead: 69 - 13.55 to the first stop line
        assert sig.node == (0, 2) and sig.kind == "light"
        assert sig.distance_m == pytest.approx(69.0 - 10.0 - 3.55, abs=0.05)
        a = sc.signals.approach[0]
        expected = LightCycle().states(0.0, town.approaches.offset_s[a:a + 1], town.approaches.axis[a:a + 1])[0]
        assert sig.state == ("green", "yellow", "red")[expected]


# -- pedestrians ------------------------------------------------------------------------------------
def test_pedestrian_body_size_and_lidar_sees_it(town):
    _, specs = load_routes()
    with town_scenarios.build_path(town, route_path(town, specs[0]), 0, config=QUIET) as sc:
        c = sc.world.client
        path = PedestrianPath(Polyline(np.array([[0.0, 0.0], [1.0, 0.0]])), np.zeros((0, 5)))
        peds = Pedestrians(c, town, [path], np.array([1.0]), np.zeros(1), PedestrianConfig(count=1), LightCycle(),
                           0.1, sc.world.ground_id)
        body = peds.body_ids[0]
        lo, hi = p.getAABB(body, physicsClientId=c)
        np.testing.assert_allclose(np.subtract(hi, lo), [0.5, 0.5, 1.7], atol=0.05)  # AABB margin
        ego = sc.ego.state()
        ahead = np.array([ego.x_m, ego.y_m]) + 12.0 * np.array([np.cos(ego.phi_rad), np.sin(ego.phi_rad)])
        p.resetBasePositionAndOrientation(body, [*ahead, 0.85], [0, 0, 0, 1], physicsClientId=c)
        scan = Lidar(sc.ego).scan()
        on_ped = scan.points_world()[scan.point_body_ids == body]
        assert len(on_ped) >= 10
        assert np.all(np.abs(on_ped[:, :2] - ahead) <= 0.25 + 1e-3) and on_ped[:, 2].max() <= 1.7 + 1e-3
        # the buildings (compound bodies of the merged layout) are seen too
        assert set(scan.point_body_ids.tolist()) & set(sc.world.static_ids)


def test_pedestrian_waits_for_its_green(town):
    i, j = node_with(town, LIGHT)
    w = town.config.sidewalk_offset_m
    x, y = town.xs_m[i], town.ys_m[j]
    # across the east arm of road h_j (walking along y): waits for the y lanes' green
    line = Polyline(np.array([[x + w, y + w], [x + w, y - w]]))
    path = PedestrianPath(line, np.array([[0.0, 2 * w, i, j, 1]]))
    cyc = LightCycle()
    offset = town.light_offset_s[i, j]
    # a time when the y phase has just turned red: its next green starts 27 s later
    t0 = float(np.mod(cyc.green_s + cyc.yellow_s - offset - cyc.phase_s, cyc.cycle_s))
    client = p.connect(p.DIRECT)
    try:
        peds = Pedestrians(client, town, [path], np.array([1.2]), np.zeros(1), PedestrianConfig(count=1), cyc, 0.1, -1)
        for k in range(265):  # 26.5 s of red for this crossing: it stays at the kerb
            peds.update(t0 + 0.1 * k)
        assert peds.s[0] == 0.0
        for k in range(265, 300):  # green from 27 s on, for 20 s >= 16 m / 1.2 m/s: it crosses
            peds.update(t0 + 0.1 * k)
        assert peds.s[0] == pytest.approx(1.2 * 0.1 * 30, abs=0.13)
        np.testing.assert_allclose(peds.positions_and_headings()[0][0], [x + w, y + w - peds.s[0]], atol=1e-9)
    finally:
        p.disconnect(client)


def test_pedestrian_paths_are_seeded_and_cross_mid_block(town):
    near = {(i, j) for i in range(6) for j in range(6)}
    a = spawn_paths(town, np.random.default_rng(3), PedestrianConfig(count=40), near, 200.0)
    b = spawn_paths(town, np.random.default_rng(3), PedestrianConfig(count=40), near, 200.0)
    np.testing.assert_array_equal(a[0][5].line.points, b[0][5].line.points)
    crossings = np.concatenate([pth.crossings for pth in a[0]])
    mid_block = crossings[crossings[:, 2] < 0]
    assert len(mid_block) >= 10 and len(crossings) - len(mid_block) >= 10
    # every vertex lies on a sidewalk centre line: 8 m from a road centre line
    pts = np.concatenate([pth.line.points for pth in a[0]])
    off = np.minimum(np.min(np.abs(pts[:, 1, None] - town.ys_m), -1), np.min(np.abs(pts[:, 0, None] - town.xs_m), -1))
    np.testing.assert_allclose(off, town.config.sidewalk_offset_m, atol=1e-9)
    assert all(pth.length_m >= 1.0 * 200.0 for pth in a[0])  # long enough for the horizon


# -- town cars --------------------------------------------------------------------------------------
def _fleet(sc, town, paths, speeds, s0, config=FleetConfig()):
    params = VehicleParams()
    cars = []
    for k, (pth, s) in enumerate(zip(paths, s0)):
        xy = pth.route.point_at(s)
        cars.append(TownCar(KinematicCar(sc.world.client, params, f"car{k}",
                                         EgoState(float(xy[0]), float(xy[1]), 0.0, float(pth.route.heading_at(s)))),
                            pth.route))
    fleet = TownFleet(cars, paths, np.asarray(speeds, float), sc.ego, None, town, LightCycle(), config, 0.1)
    fleet.s_m[:] = s0
    return fleet


def test_town_car_stops_at_red_and_keeps_its_gap(town):
    i, j = node_with(town, LIGHT)
    path = town.lane_path([(i - 1, j), (i, j), (i + 1, j)], 20.0, 50.0)  # east, through the light
    cyc = LightCycle()
    a = path.stop_approach[0]
    # t0: the x phase turns red (all-red + the y phase: 27 s of red ahead)
    t0 = float(np.mod(cyc.green_s + cyc.yellow_s - town.approaches.offset_s[a], cyc.cycle_s))
    _, specs = load_routes()
    with town_scenarios.build_path(town, route_path(town, specs[5]), 0, config=QUIET) as sc:
        # the leader 40 m before the stop line, the follower 20 m behind it, both at 7 m/s
        s_lead = path.stop_s_m[0] - 40.0
        fleet = _fleet(sc, town, [path, path], [7.0, 7.0], [s_lead, s_lead - 20.0])
        fleet.v_mps[:] = 7.0
        for k in range(200):  # 20 s, all red for this approach
            fleet.update(t0 + 0.1 * k)
        front = fleet.s_m + fleet.front_m
        assert np.all(fleet.v_mps == 0.0)
        gap_line = path.stop_s_m[0] - front[0]
        assert 0.5 <= gap_line <= FleetConfig().stop_line_gap_m + 0.5
        # the follower stands behind the leader, bumper to bumper 2-6 m (the corridor's discs
        # and the 2.5 m standstill gap, quantised by the 1 m samples)
        lead_rear_bumper = fleet.s_m[0] + fleet.centre_m - VehicleParams().length_m / 2
        assert 2.0 <= lead_rear_bumper - front[1] <= 6.0
        for k in range(200, 300):  # green from 27 s on: both drive off
            fleet.update(t0 + 0.1 * k)
        assert fleet.s_m[0] + fleet.front_m > path.stop_s_m[0] and np.all(fleet.v_mps > 1.0)


def test_town_car_stops_at_a_stop_sign_then_goes(town):
    i, j = node_with(town, STOP)
    path = town.lane_path([(i - 1, j), (i, j), (i + 1, j)], 20.0, 50.0)
    _, specs = load_routes()
    with town_scenarios.build_path(town, route_path(town, specs[5]), 0, config=QUIET) as sc:
        fleet = _fleet(sc, town, [path], [7.0], [path.stop_s_m[0] - 40.0])
        fleet.v_mps[:] = 7.0
        v, front = [], []
        for k in range(250):
            fleet.update(0.1 * k)
            v.append(fleet.v_mps[0])
            front.append(fleet.s_m[0] + fleet.front_m)
        v, front = np.array(v), np.array(front)
        before = front < path.stop_s_m[0]
        assert v[before].min() == 0.0  # a full stop before the line
        stood = np.sum((v == 0.0) & before) * 0.1
        assert FleetConfig().stop_hold_s - 0.1 <= stood <= FleetConfig().stop_hold_s + 0.3
        assert front[-1] > path.stop_s_m[0] + 20.0  # then it went on


def test_polyline_bundle_matches_each_polyline():
    a = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    b = Polyline(np.array([[5.0, 5.0], [5.0, -5.0]]))
    bundle = PolylineBundle([a, b])
    s = np.array([[3.0, 15.0, 40.0], [2.5, -1.0, 7.0]])
    pts = bundle.point_at(s)
    np.testing.assert_allclose(pts[0], a.point_at(s[0]))
    np.testing.assert_allclose(pts[1], b.point_at(s[1]))
    np.testing.assert_allclose(bundle.heading_at(s)[1], b.heading_at(s[1]))
