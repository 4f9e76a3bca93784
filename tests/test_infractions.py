"""Infractions and the driving score: the formula on hand-made events, the detectors on
synthetic states, and closed-loop events in the town with the reference driver."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from sim_pybullet import infractions as inf
from sim_pybullet.pedestrians import PedestrianConfig, PedestrianPath, Pedestrians
from sim_pybullet.route import Polyline
from sim_pybullet.runner import ReferenceDriver, run_episode
from sim_pybullet.scenarios import town as town_scenarios
from sim_pybullet.signals import LIGHT, RED, STOP, LightCycle
from sim_pybullet.state import Command, EgoState
from sim_pybullet.town import build_town, load_routes
from sim_pybullet.town_traffic import FleetConfig
from sim_pybullet.traffic import LqrPathFollower
from sim_pybullet.vehicle import VehicleParams

QUIET = town_scenarios.TownEpisodeConfig(fleet=FleetConfig(count=0), pedestrians=PedestrianConfig(count=0))
FRONT_M = VehicleParams().centre_offset_m + VehicleParams().length_m / 2


@pytest.fixture(scope="module")
def town():
    return build_town(load_routes()[0])


def node_with(town, control: int):
    for i in range(1, town.config.nodes_x - 1):
        for j in range(town.config.nodes_y):
            if town.control[i, j] == control:
                return i, j
    raise AssertionError(control)


def ev(kind: str, t: float = 0.0) -> inf.Infraction:
    return inf.Infraction(t, kind, "x", 0.0, 0.0)


# -- the score ------------------------------------------------------------------------------------
def test_score_of_a_hand_made_event_list():
    events = [ev(inf.COLLISION_PEDESTRIAN), ev(inf.COLLISION_VEHICLE), ev(inf.COLLISION_VEHICLE),
              ev(inf.RED_LIGHT), ev(inf.STOP_SIGN), ev(inf.COLLISION_LAYOUT), ev(inf.BLOCKED)]
    score = inf.route_score(0.8, events)
    # 0.50 * 0.60^2 * 0.70 * 0.80 * 0.65 = 0.065520 (blocked: no coefficient)
    assert score.infraction_penalty == pytest.approx(0.06552, abs=1e-12)
    assert score.driving_score == pytest.approx(0.8 * 0.06552, abs=1e-12)
    assert score.counts[inf.COLLISION_VEHICLE] == 2 and score.counts[inf.ROUTE_DEVIATION] == 0
    assert inf.route_score(1.0, []).driving_score == 1.0
    assert inf.route_score(0.5, [ev(inf.RED_LIGHT)] * 3).driving_score == pytest.approx(0.5 * 0.343)
    assert dict(inf.PENALTY) == {inf.COLLISION_PEDESTRIAN: 0.5, inf.COLLISION_VEHICLE: 0.6,
                                 inf.COLLISION_LAYOUT: 0.65, inf.RED_LIGHT: 0.7, inf.STOP_SIGN: 0.8}
    with pytest.raises(ValueError, match="kind='speeding'"):
        ev("speeding")
    with pytest.raises(KeyError, match="speeding"):
        inf.infraction_penalty({"speeding": 1})
    with pytest.raises(ValueError, match="completion"):
        inf.route_score(1.2, [])


# -- the detectors on synthetic states ----------------------------------------------------------------
@dataclass(frozen=True)
class FakeContact:
    t_s: float
    body_id: int
    name: str
    kind: str
    x_m: float = 0.0
    y_m: float = 0.0


def straight_monitor(town, control: int, config=inf.MonitorConfig()):
    """A monitor on the straight path east through a node with ``control``, and that path."""
    i, j = node_with(town, control)
    path = town.lane_path([(i - 1, j), (i, j), (i + 1, j)], 20.0, 50.0)
    return inf.InfractionMonitor(path.route, town.approaches, LightCycle(), FRONT_M, config), path


def drive(monitor, path, s_from: float, s_to: float, v_mps: float, t0: float, dt: float = 0.1):
    """Feed states moving along ``path`` from rear-axle arc length s_from to s_to at v (one
    tick at s_from when v is 0)."""
    t, s, ended = t0, s_from, None
    while s <= s_to and ended is None:
        if v_mps == 0.0 and t > t0:
            break
        xy = path.route.point_at(s)
        ended = monitor.observe(t, EgoState(float(xy[0]), float(xy[1]), v_mps, float(path.route.heading_at(s))), [])
        s += max(v_mps, 0.0) * dt
        t += dt
    return ended


def test_red_light_crossing_is_counted_and_green_is_not(town):
    mon, path = straight_monitor(town, LIGHT)
    a = path.stop_approach[0]
    cyc = LightCycle()
    line = path.stop_s_m[0] - FRONT_M  # rear-axle arc length when the front bumper is on the line
    red_t = float(np.mod(cyc.green_s + cyc.yellow_s + 1.0 - town.approaches.offset_s[a], cyc.cycle_s))
    drive(mon, path, line - 20.0, line + 10.0, 7.0, red_t - 20.0 / 7.0)
    assert [e.kind for e in mon.events] == [inf.RED_LIGHT]
    assert cyc.states(mon.events[0].t_s, town.approaches.offset_s[a:a + 1], town.approaches.axis[a:a + 1])[0] == RED
    mon, path = straight_monitor(town, LIGHT)
    green_t = float(np.mod(5.0 - town.approaches.offset_s[a], cyc.cycle_s))
    drive(mon, path, line - 20.0, line + 10.0, 7.0, green_t - 20.0 / 7.0)
    assert mon.events == []


def test_stop_sign_needs_a_full_stop_in_the_zone(town):
    mon, path = straight_monitor(town, STOP)
    line = path.stop_s_m[0] - FRONT_M
    drive(mon, path, line - 30.0, line + 10.0, 0.5, 0.0)  # rolls through at 0.5 m/s
    assert [e.kind for e in mon.events] == [inf.STOP_SIGN]
    mon, path = straight_monitor(town, STOP)
    drive(mon, path, line - 30.0, line - 3.0, 5.0, 0.0)
    drive(mon, path, line - 3.0, line - 3.0, 0.0, 10.0)  # one tick standing 3 m before the line
    drive(mon, path, line - 2.9, line + 10.0, 5.0, 11.0)
    assert mon.events == []
    mon, path = straight_monitor(town, STOP)
    drive(mon, path, line - 30.0, line - 12.0, 5.0, 0.0)
    drive(mon, path, line - 12.0, line - 12.0, 0.0, 10.0)  # stood, but 12 m out: outside the 8 m zone
    drive(mon, path, line - 11.9, line + 10.0, 5.0, 11.0)
    assert [e.kind for e in mon.events] == [inf.STOP_SIGN]


def test_blocked_route_deviation_and_repeated_contacts(town):
    mon, path = straight_monitor(town, LIGHT, inf.MonitorConfig(blocked_s=60.0))
    xy = path.route.point_at(30.0)
    h = float(path.route.heading_at(30.0))
    still = EgoState(float(xy[0]), float(xy[1]), 0.0, h)
    ends = [mon.observe(0.1 * k, still, []) for k in range(1, 602)]
    assert ends[-1] == inf.BLOCKED and ends.count(None) == 600  # 60 s after the first tick, not before
    mon, path = straight_monitor(town, LIGHT)
    off = EgoState(float(xy[0]), float(xy[1] - 30.5), 5.0, h)  # the path runs along x here
    assert mon.observe(1.0, still, []) is None
    assert mon.observe(1.1, off, []) == inf.ROUTE_DEVIATION
    mon, _ = straight_monitor(town, LIGHT)
    mon.observe(1.0, still, [FakeContact(1.0, 7, "building", "static")])
    mon.observe(3.0, still, [FakeContact(3.0, 7, "building", "static")])  # the same body within 5 s
    mon.observe(3.0, still, [FakeContact(3.0, 9, "car1", "vehicle")])
    mon.observe(9.0, still, [FakeContact(9.0, 7, "building", "static")])
    assert [e.kind for e in mon.events] == [inf.COLLISION_LAYOUT, inf.COLLISION_VEHICLE, inf.COLLISION_LAYOUT]


# -- closed loop in the town ----------------------------------------------------------------------------
def test_reference_driver_runs_a_red_light(town):
    with town_scenarios.build("town_r00", 0) as sc:
        log = run_episode(sc, ReferenceDriver(), max_ticks=100)
    red = [e for e in log.infractions if e.kind == inf.RED_LIGHT]
    assert len(red) == 1 and red[0].what == "light(0, 2)"
    a = town.approaches.index((0, 2), 1)  # the lane into (0, 2) heading north
    assert LightCycle().states(red[0].t_s, town.approaches.offset_s[a:a + 1], town.approaches.axis[a:a + 1])[0] == RED
    # the front bumper on the stop line: 69 m from the route start
    assert sc.route.project(np.array([red[0].x_m, red[0].y_m])).s_m + FRONT_M == pytest.approx(69.0, abs=0.8)


def test_pedestrian_crossing_in_front_of_the_reference_driver_is_hit(town):
    path = town.lane_path([(0, 2), (1, 2), (2, 2)], 20.0, 50.0)  # east along y = 198.25
    with town_scenarios.build_path(town, path, 0, config=QUIET) as sc:
        # 1.4 m/s from 4.25 m right of the ego's lane centre, at x = 57: in the lane when the
        # ego's front (33.55 + 7 t) gets there, t = 3.3 s
        walk = PedestrianPath(Polyline(np.array([[57.0, 194.0], [57.0, 208.0]])), np.zeros((0, 5)))
        peds = Pedestrians(sc.world.client, town, [walk], np.array([1.4]), np.zeros(1), PedestrianConfig(count=1),
                           LightCycle(), 0.1, sc.world.ground_id)
        sc.actors = (peds,) + sc.actors
        log = run_episode(sc, ReferenceDriver(), max_ticks=60)
    hits = [e for e in log.infractions if e.kind == inf.COLLISION_PEDESTRIAN]
    assert len(hits) == 1 and hits[0].what == "pedestrian0"
    assert 3.0 <= hits[0].t_s <= 4.1
    assert log.pedestrian_collisions == 1 and not peds.active[0]  # knocked down
    assert log.end_reason == "truncated"  # the route goes on after a collision
    score = inf.route_score(log.completion, log.infractions)
    assert score.infraction_penalty == pytest.approx(0.5)


class StopAtSigns:
    """Tracks the route; before a stop sign brakes to ``min_speed_mps`` 1 m before the line,
    stands 1 s there when ``min_speed_mps`` is 0, then drives on. Reads ``Observation.signal``."""

    name = "stopper"
    needs_lidar = False
    reads_signals = True

    def __init__(self, min_speed_mps: float):
        self.min_speed_mps = min_speed_mps

    def reset(self, scenario) -> None:
        self.follower = LqrPathFollower(scenario.ego.params.wheelbase_m)
        self.stood_s = 0.0

    def act(self, obs) -> Command:
        v = obs.ref_speed_mps
        sig = obs.signal
        if sig is not None and sig.kind == "stop" and self.stood_s < 1.0:
            v = max(self.min_speed_mps, math.sqrt(2.0 * 2.0 * max(sig.distance_m - 1.0, 0.0)))
            if obs.ego.v_mps < 0.05 and sig.distance_m < 3.0:
                self.stood_s += 0.1
        return self.follower.command(obs.ego, obs.route, v)


@pytest.mark.parametrize("min_speed, expected", [(0.0, 0), (1.5, 1)])
def test_stop_without_a_full_stop_is_counted(town, min_speed, expected):
    i, j = node_with(town, STOP)
    path = town.lane_path([(i - 1, j), (i, j), (i + 1, j)], 20.0, 50.0)
    with town_scenarios.build_path(town, path, 0, config=QUIET) as sc:
        log = run_episode(sc, StopAtSigns(min_speed), max_ticks=250)
    stops = [e for e in log.infractions if e.kind == inf.STOP_SIGN]
    assert len(stops) == expected
    ego = np.asarray(log.ego)
    passed = sc.route.arc_lengths(ego[:, :2]) + FRONT_M > path.stop_s_m[0] + 5.0
    assert passed[-1]  # it went on past the line either way
    assert (ego[:, 2].min() < 0.1) == (expected == 0)
