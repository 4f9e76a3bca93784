"""The six scenarios: seeded, randomised, and hard for a driver that ignores the traffic."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from sim_pybullet import scenarios
from sim_pybullet.runner import Observation, ReferenceDriver, run_episode
from sim_pybullet.scenarios.base import empty_road
from sim_pybullet.state import Command

COLLIDING = ("overtake", "opposite", "side_cutoff_left", "side_cutoff_right", "multi_vehicle")
HARD_SEEDS = range(20)
MIN_COLLISION_RATE = 0.9  # issue: a reference-follower must collide in >= 90% of seeds 0-19


@pytest.mark.parametrize("name", COLLIDING)
@pytest.mark.slow
def test_reference_follower_collides(name):
    collided = []
    for seed in HARD_SEEDS:
        with scenarios.build(name, seed) as sc:
            log = run_episode(sc, ReferenceDriver())
        assert log.error is None, log.error
        collided.append(log.collisions > 0)
    rate = np.mean(collided)
    assert rate >= MIN_COLLISION_RATE, f"{name}: reference follower collided in {rate:.0%} of seeds"


@pytest.mark.slow
def test_rear_passby_passes_closer_than_safe_gap():
    for seed in HARD_SEEDS:
        with scenarios.build("rear_passby", seed) as sc:
            log = run_episode(sc, ReferenceDriver())
        assert log.error is None, log.error
        assert log.min_gap_m < log.safe_gap_m, f"seed {seed}: min gap {log.min_gap_m:.2f} m"
        # The pass happens alongside, not from behind.
        assert log.completion > 0.99 or log.collisions > 0


@pytest.mark.parametrize("name", scenarios.SCENARIOS)
def test_seed_randomises_and_is_deterministic(name):
    infos = []
    for seed in (3, 4):
        with scenarios.build(name, seed) as sc:
            infos.append(sc.info)
            assert sc.route.length_m > 100.0
            assert sc.episode_s > sc.route.length_m / sc.ref_speed_mps
            assert len(sc.world.layout.boxes) > 10, "static scenery along the road"
            assert len(sc.traffic) >= 1
    assert infos[0] != infos[1]
    assert infos[0].keys() == infos[1].keys()
    with scenarios.build(name, 3) as sc:
        assert sc.info == infos[0]


def test_same_seed_same_episode():
    logs = []
    for _ in range(2):
        with scenarios.build("side_cutoff_right", 7) as sc:
            logs.append(run_episode(sc, ReferenceDriver()).arrays())
    for key in ("ego", "agents", "command", "gap_m"):
        np.testing.assert_array_equal(logs[0][key], logs[1][key])


def test_route_completed_on_empty_road():
    with empty_road(episode_s=30.0) as sc:
        log = run_episode(sc, ReferenceDriver())
    assert log.end_reason == "route_completed"
    assert log.completion == pytest.approx(1.0)
    assert log.collisions == 0 and log.static_collisions == 0
    # 105 m from the start to 5 m before the end, at 10 m/s
    assert log.duration_s == pytest.approx(10.5, abs=0.5)
    lateral = sc.route.signed_distances(log.arrays()["ego"][:, :2])
    assert np.max(np.abs(lateral)) < 0.15


def test_timeout():
    with empty_road(episode_s=3.0) as sc:
        log = run_episode(sc, ReferenceDriver())
    assert log.end_reason == "timeout"
    assert log.duration_s == pytest.approx(3.0)
    assert 0.2 < log.completion < 0.35


class _Disconnecting:
    """Kills the physics client mid-episode, as a crashed PyBullet would."""

    name = "disconnecting"
    needs_lidar = False

    def __init__(self, world):
        self.world = world
        self.ticks = 0

    def reset(self, scenario):
        pass

    def act(self, observation: Observation) -> Command:
        self.ticks += 1
        if self.ticks == 5:
            p.disconnect(physicsClientId=self.world.client)
        return Command(observation.ref_speed_mps, 0.0)


def test_pybullet_failure_is_recorded_not_raised():
    with scenarios.build("overtake", 0) as sc:
        log = run_episode(sc, _Disconnecting(sc.world))
    assert log.end_reason == "error"
    assert "error" in log.error.lower()
    assert len(log.t_s) == 4  # ticks before the failing one are kept


def test_lidar_snapshots_recorded():
    with scenarios.build("overtake", 1) as sc:
        log = run_episode(sc, ReferenceDriver(), snapshot_times_s=(0.0, 1.0))
    assert [round(t, 1) for t, _ in log.lidar_snapshots] == [0.0, 1.0]
    pts = log.lidar_snapshots[0][1]
    assert pts.shape[1] == 3 and len(pts) > 1000


def test_unknown_scenario_lists_choices():
    with pytest.raises(ValueError, match="overtake.*multi_vehicle"):
        scenarios.build("nope", 0)
    with pytest.raises(ValueError, match="seed"):
        scenarios.build("overtake", -1)


def test_max_ticks_truncates():
    with empty_road(episode_s=30.0) as sc:
        log = run_episode(sc, ReferenceDriver(), max_ticks=7)
    assert log.end_reason == "truncated" and len(log.t_s) == 7
