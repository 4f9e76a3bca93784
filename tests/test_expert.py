"""The privileged expert driver (observenet.data.expert): safe, varied, within the vehicle limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from observenet.data.expert import ExpertDriver, ExpertStyle
from sim_pybullet import scenarios
from sim_pybullet.runner import Driver, EpisodeLog, run_episode
from sim_pybullet.scenarios.base import empty_road
from sim_pybullet.vehicle import VehicleParams

CASES = [("overtake", 0), ("overtake", 1), ("opposite", 0), ("opposite", 1),
         ("side_cutoff_left", 0), ("side_cutoff_left", 1), ("rear_passby", 0), ("rear_passby", 1)]
_LOGS: dict[tuple[str, int], EpisodeLog] = {}


def _episode(name: str, seed: int) -> EpisodeLog:
    if (name, seed) not in _LOGS:
        with scenarios.build(name, seed) as sc:
            _LOGS[(name, seed)] = run_episode(sc, ExpertDriver(np.random.default_rng(seed)))
    return _LOGS[(name, seed)]


def test_is_a_driver():
    drv = ExpertDriver(np.random.default_rng(0))
    assert isinstance(drv, Driver)
    assert drv.name == "expert" and drv.needs_lidar is False


@pytest.mark.parametrize("name,seed", CASES)
@pytest.mark.slow
def test_completes_without_collision(name, seed):
    log = _episode(name, seed)
    assert log.error is None, log.error
    assert log.collisions == 0 and log.static_collisions == 0, log.contacts
    assert log.end_reason == "route_completed", (log.end_reason, log.completion)


@pytest.mark.slow
def test_rear_passby_widens_the_gap():
    # The reference driver lets the passer by at ~0.4 m (test_scenarios); the expert makes room.
    for seed in (0, 1):
        assert _episode("rear_passby", seed).min_gap_m > 0.8


@pytest.mark.slow
def test_commands_within_vehicle_limits():
    p = VehicleParams()
    for name, seed in CASES:
        cmd = _episode(name, seed).arrays()["command"]
        assert np.all(np.isfinite(cmd))
        assert np.all((cmd[:, 0] >= p.min_speed_mps) & (cmd[:, 0] <= p.max_speed_mps))
        assert np.all(np.abs(cmd[:, 1]) <= p.max_steer_rad + 1e-12)
        # Steering commands move no faster than the steering-rate limit allows in a tick.
        assert np.all(np.abs(np.diff(cmd[:, 1])) <= p.max_steer_rate_radps * 0.1 + 1e-9)


@pytest.mark.slow
def test_styles_differ_and_change_the_trajectory():
    styles = [ExpertStyle.sample(np.random.default_rng(s)) for s in (0, 1, 2)]
    assert styles[0] != styles[1] != styles[2]
    for field in ("speed_factor", "preferred_gap_m", "aggressiveness"):
        assert len({getattr(s, field) for s in styles}) == 3
    runs = []
    for rng_seed in (0, 1):
        with scenarios.build("overtake", 5) as sc:
            runs.append(run_episode(sc, ExpertDriver(np.random.default_rng(rng_seed))).arrays())
    n = min(len(runs[0]["t_s"]), len(runs[1]["t_s"]))
    diff = np.abs(runs[0]["ego"][:n, :3] - runs[1]["ego"][:n, :3]).max(0)
    assert diff[:2].max() > 1.0 or diff[2] > 0.5, diff


@pytest.mark.slow
def test_same_rng_same_episode():
    logs = []
    for _ in range(2):
        with scenarios.build("side_cutoff_right", 2) as sc:
            logs.append(run_episode(sc, ExpertDriver(np.random.default_rng(7))).arrays())
    for key in ("ego", "command"):
        np.testing.assert_array_equal(logs[0][key], logs[1][key])


@pytest.mark.parametrize("style", [ExpertStyle(), ExpertStyle.sample(np.random.default_rng(3))])
def test_tracks_reference_on_empty_road(style):
    with empty_road() as sc:
        log = run_episode(sc, ExpertDriver(np.random.default_rng(0), style=style))
        lateral = sc.route.signed_distances(log.arrays()["ego"][:, :2])
    assert log.end_reason == "route_completed"
    assert np.abs(lateral).max() < 0.3, np.abs(lateral).max()


def test_style_validation_and_sampling_ranges():
    with pytest.raises(ValueError):
        ExpertStyle(aggressiveness=1.5)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = ExpertStyle.sample(rng)
        assert 0.85 <= s.speed_factor <= 1.1
        assert s.margin_m > 0 and s.decel_mps2 < VehicleParams().max_decel_mps2
    assert dataclasses.is_dataclass(ExpertStyle) and ExpertStyle.__dataclass_params__.frozen
