"""The entering-car diagnosis (observenet/model/entering.py): ages on the grid, the flow's
velocity and the displacement a predicted grid implies, on scenes with known motion."""

import numpy as np
import torch

from observenet.model.entering import ages_on_grid, flow_velocity, implied_speed
from observenet.perception import GridSpec

SPEC = GridSpec()  # 128 x 128 cells of 0.8 m, x and y in [-51.2, 51.2)


def test_age_counts_from_the_tick_a_car_comes_inside_the_square():
    t = np.arange(100)
    ego = np.zeros((100, 4))  # standing at the origin, facing +x
    closing = np.stack([80.0 - 1.0 * t, np.full(100, 1.75), np.full(100, 10.0), np.full(100, np.pi)], 1)  # 10 m/s
    parked = np.tile([10.0, -3.0, 0.0, 0.0], (100, 1))  # on the grid from the first tick
    age = ages_on_grid(ego, np.stack([closing, parked], 1), SPEC, 0.1)
    first = int(np.ceil(80.0 - SPEC.x_max_m))  # x < 51.2 m from tick 29 on
    assert np.isnan(age[:first, 0]).all() and age[first, 0] == 0.0
    assert np.isclose(age[first + 10, 0], 1.0)
    assert np.isnan(age[:, 1]).all()  # no known entry


def test_age_is_taken_in_the_ego_frame_of_each_tick():
    t = np.arange(100)
    ego = np.stack([1.0 * t, np.zeros(100), np.full(100, 10.0), np.zeros(100)], 1)  # 10 m/s along +x
    ahead = np.tile([120.0, 0.0, 0.0, 0.0], (100, 1))[:, None]  # a stopped car 120 m down the road
    age = ages_on_grid(ego, ahead, SPEC, 0.1)
    first = int(np.ceil(120.0 - SPEC.x_max_m))  # 120 - t < 51.2 m from tick 69 on
    assert np.isnan(age[:first]).all() and age[first, 0] == 0.0 and np.isclose(age[-1, 0], (99 - first) * 0.1)
    turned = ego.copy()
    turned[:, 3] = np.pi / 4  # facing 45 deg: the car, r = 120 - t ahead, is at (r, -r) / sqrt(2)
    first45 = int(np.ceil(120.0 - SPEC.x_max_m * np.sqrt(2)))  # inside the square from r < 72.4 m
    age45 = ages_on_grid(turned, ahead, SPEC, 0.1)
    assert np.isnan(age45[:first45]).all() and age45[first45, 0] == 0.0


def test_flow_velocity_recovers_a_car_moving_at_a_known_speed():
    prev = np.zeros((128, 128), np.uint8)
    prev[60:66, 40:43] = 1  # a car-sized block of cells
    last = np.roll(np.roll(prev, -4, axis=0), 2, axis=1)  # 4 rows up (+x) and 2 columns right (-y) a frame
    v = flow_velocity(prev, last, last > 0, SPEC.resolution_m, 0.5)
    assert np.allclose(v, [4 * 0.8 / 0.5, -2 * 0.8 / 0.5], atol=0.8), v  # [6.4, -3.2] m/s


def test_the_implied_speed_is_the_best_matching_shift_along_the_heading():
    footprint = np.zeros((64, 64), np.uint8)
    footprint[30:36, 20:23] = 1  # a car facing -x (rows grow to -x): heading pi
    prob = torch.zeros(2, 64, 64)
    prob[0, 34:40, 20:23] = 0.6  # at 0.5 s: 4 rows on (3.2 m toward -x): 6.4 m/s
    prob[1, 38:44, 20:23] = 0.5  # at 1.0 s: 8 rows on: 6.4 m/s
    prob[1, 30:36, 40:43] = 0.9  # a brighter car beside it, off the heading line
    speed, best = implied_speed(prob, footprint, np.pi, np.array([0.5, 1.0]), 0.8)
    assert np.allclose(speed, [6.4, 6.4]) and np.allclose(best, [0.6, 0.5])
    backwards, _ = implied_speed(prob, footprint, 0.0, np.array([0.5, 1.0]), 0.8)  # the same blob, facing +x
    assert np.allclose(backwards, [-6.4, -6.4])
