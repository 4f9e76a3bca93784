"""Closed-loop metrics (observenet.eval.metrics) on hand-made EpisodeLogs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from observenet.eval import metrics as M
from sim_pybullet.runner import Contact, EpisodeLog
from sim_pybullet.vehicle import VehicleParams

DT = 0.1


def make_log(route_xy, ego_rows, commands=None, agents=None, *, n_agents=0, dt=DT,
             tick_s=None, contacts=(), completion=0.0, end_reason="timeout") -> EpisodeLog:
    """An EpisodeLog with one row per ego state [x, y, v, phi(, yaw_rate)]."""
    log = EpisodeLog("test", 0, "reference", dt, np.asarray(route_xy, float), 5.0, 2.0,
                     [f"car{i}" for i in range(n_agents)])
    ego_rows = [np.r_[np.asarray(r, float), np.zeros(5 - len(r))] for r in ego_rows]
    commands = commands if commands is not None else [(0.0, 0.0)] * len(ego_rows)
    for k, row in enumerate(ego_rows):
        log.t_s.append(k * dt)
        log.ego.append(row)
        log.command.append(tuple(commands[k]))
        log.agents.append(np.asarray(agents[k], float).reshape(-1, 4) if agents is not None
                          else np.zeros((0, 4)))
        log.gap_m.append(float("inf"))
        log.tick_s.append(tick_s[k] if tick_s is not None else 1e-3)
    log.contacts.extend(contacts)
    log.completion = completion
    log.end_reason = end_reason
    return log


STRAIGHT = [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [40.0, 0.0]]


# -- cross-track error ---------------------------------------------------------------------
@pytest.mark.parametrize("y, expected", [(0.5, 0.5), (-0.3, -0.3)])
def test_straight_route_cross_track_sign(y, expected):
    xs = np.linspace(0.0, 39.0, 25)
    log = make_log(STRAIGHT, [[x, y, 5.0, 0.0] for x in xs])
    e_ct = M.series(log)["e_ct"]
    np.testing.assert_allclose(e_ct, np.full(len(xs), expected), atol=1e-12)
    assert M.episode_metrics(log)["e_ct_m"] == pytest.approx(abs(expected))


def test_ninety_degree_turn_with_points_past_the_corner():
    route = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]  # left turn at (10, 0)
    pts = [[5.0, 1.0],    # left of the first leg
           [9.0, 5.0],    # inside the corner, left of the second leg (heading +y)
           [11.0, 5.0],   # right of the second leg
           [11.0, -1.0],  # outside the corner: closest point is the vertex
           [12.0, 0.0],   # on the first leg's extension, past the corner: outside, right
           [11.0, 13.0],  # past the route's end: offset from the extended last leg
           [-2.0, 0.5]]   # before the start: offset from the extended first leg
    log = make_log(route, [[x, y, 0.0, 0.0] for x, y in pts])
    ser = M.series(log)
    np.testing.assert_allclose(ser["e_ct"], [1.0, 1.0, -1.0, -math.sqrt(2), -2.0, -1.0, 0.5],
                               atol=1e-12)
    # route heading: first leg 0, second leg pi/2, the bisector pi/4 at the vertex
    np.testing.assert_allclose(ser["e_heading"],
                               [0.0, -np.pi / 2, -np.pi / 2, -np.pi / 4, -np.pi / 4, -np.pi / 2, 0.0],
                               atol=1e-12)


def test_cross_track_matches_route_signed_distances_on_a_dense_curve():
    from sim_pybullet.route import Route

    a = np.linspace(0.0, np.pi / 2, 80)
    route = Route(np.stack([30 * np.cos(a), 30 * np.sin(a)], 1))
    rng = np.random.default_rng(0)
    ang = rng.uniform(0.05, np.pi / 2 - 0.05, 50)
    r = 30 + rng.uniform(-2, 2, 50)
    xy = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    log = make_log(route.points, [[x, y, 0.0, 0.0] for x, y in xy])
    np.testing.assert_allclose(M.series(log)["e_ct"], route.signed_distances(xy), atol=1e-9)
    # counter-clockwise arc: outside (r > 30) is right of the route
    np.testing.assert_allclose(M.series(log)["e_ct"], 30 - r, atol=0.02)


def test_polynomial_matches_polyline_on_gently_curved_route():
    x = np.arange(0.0, 80.0, 0.5)
    route = np.stack([x, 0.004 * x**2], 1)  # curvature radius >= 125 m
    xs = np.linspace(10.0, 60.0, 11)
    off = np.linspace(-0.8, 0.8, 11)
    heading = np.arctan(0.008 * xs)
    nx, ny = -np.sin(heading), np.cos(heading)
    ego = [[X + d * a, 0.004 * X**2 + d * b, 5.0, h] for X, d, a, b, h in zip(xs, off, nx, ny, heading)]
    log = make_log(route, ego)
    line = M.series(log, cross_track="polyline")["e_ct"]
    poly = M.series(log, cross_track="polynomial")["e_ct"]
    np.testing.assert_allclose(line, off, atol=2e-3)
    np.testing.assert_allclose(poly, line, atol=5e-3)
    assert M.episode_metrics(log, cross_track="polynomial")["e_ct_m"] == pytest.approx(
        np.mean(np.abs(off)), abs=5e-3)


def test_polynomial_is_eq9_along_the_ego_y_axis():
    # Straight route, ego 0.5 m left with heading error 0.3: in the ego frame the route's
    # y-intercept is -0.5 / cos(0.3), so eq. 9 (sign flipped to positive-left) gives 0.5/cos(0.3).
    log = make_log(STRAIGHT, [[15.0, 0.5, 5.0, 0.3]])
    assert M.series(log, cross_track="polynomial")["e_ct"][0] == pytest.approx(0.5 / math.cos(0.3))
    assert M.series(log)["e_ct"][0] == pytest.approx(0.5)
    # the single-tick function on a known parabola in the ego frame: g(0) = -1.25
    xe = np.linspace(-5, 15, 30)
    ref = np.stack([xe, -1.25 + 0.1 * xe - 0.02 * xe**2], -1)
    assert M.polynomial_cross_track(ref, degree=2) == pytest.approx(1.25)
    batch = np.stack([ref, ref + [0.0, 2.0]])
    np.testing.assert_allclose(M.polynomial_cross_track(batch, degree=3), [1.25, -0.75])


def test_bad_cross_track_option_raises():
    with pytest.raises(ValueError):
        M.series(make_log(STRAIGHT, [[1.0, 0.0, 0.0, 0.0]]), cross_track="spline")


# -- orientation error ---------------------------------------------------------------------
def test_heading_error_wraps_at_pi():
    route = [[40.0, 0.0], [0.0, 0.0]]  # heading pi
    log = make_log(route, [[20.0, 0.0, 0.0, -np.pi + 0.1], [20.0, 0.0, 0.0, np.pi - 0.1],
                           [20.0, 0.0, 0.0, 3 * np.pi + 0.2]])
    ser = M.series(log)
    np.testing.assert_allclose(ser["e_heading"], [0.1, -0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(ser["e_phi"], [0.1, -0.1, 0.2], atol=1e-12)  # v = 0
    assert M.episode_metrics(log)["e_heading_rad"] == pytest.approx((0.1 + 0.1 + 0.2) / 3)
    # e_ct is along the route's left normal (-y for heading pi): (20, 1) is right of it
    assert M.series(make_log(route, [[20.0, 1.0, 0.0, np.pi]]))["e_ct"][0] == pytest.approx(-1.0)


def test_eq10_yaw_term():
    L = VehicleParams().wheelbase_m
    assert M.DEFAULT_WHEELBASE_M == pytest.approx(2.6) and L == pytest.approx(2.6)
    log = make_log(STRAIGHT, [[5.0, 0.0, 5.0, 0.05], [6.0, 0.0, 8.0, -0.02]],
                   commands=[(5.0, 0.1), (8.0, -0.2)])
    ser = M.series(log)
    expected = [0.05 + 5.0 / 2.6 * 0.1, -0.02 + 8.0 / 2.6 * -0.2]
    np.testing.assert_allclose(ser["e_phi"], expected, atol=1e-12)
    np.testing.assert_allclose(ser["e_heading"], [0.05, -0.02], atol=1e-12)
    np.testing.assert_allclose(M.series(log, wheelbase_m=4.0)["e_phi"],
                               [0.05 + 5.0 / 4.0 * 0.1, -0.02 + 8.0 / 4.0 * -0.2], atol=1e-12)
    assert M.episode_metrics(log)["e_phi_rad"] == pytest.approx(np.mean(np.abs(expected)))


# -- command rates -------------------------------------------------------------------------
def test_command_differences():
    v = [0.0, 1.0, 2.0, 2.0]
    cmd = [(1.0, 0.0), (3.0, 0.1), (2.0, -0.1), (2.0, -0.1)]  # a = [10, 20, 0, 0] m/s^2
    log = make_log(STRAIGHT, [[i, 0.0, vi, 0.0] for i, vi in enumerate(v)], commands=cmd)
    ser = M.series(log)
    np.testing.assert_allclose(ser["e_a"], [0.0, 10.0, 20.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ser["e_delta"], [0.0, 0.1, 0.2, 0.0], atol=1e-12)
    m = M.episode_metrics(log)
    assert m["e_a_mps2"] == pytest.approx(10.0)  # mean of the 3 differences
    assert m["e_delta_rad"] == pytest.approx(0.1)
    assert all(len(ser[k]) == 4 for k in M.SERIES_KEYS)


# -- time to collision ---------------------------------------------------------------------
def test_head_on_ttc():
    # ego at 10 m/s along +x, oncoming car at 5 m/s; rear axles 50 m apart
    ego = [[0.0, 0.0, 10.0, 0.0], [1.0, 0.0, 10.0, 0.0]]
    agents = [[[50.0, 0.0, np.pi, 5.0]], [[49.5, 0.0, np.pi, 5.0]]]
    log = make_log(STRAIGHT, ego, agents=agents, n_agents=1)
    # point discs on the rear axles: touch when 50 - 15 t = 2 * 1.0
    assert M.min_time_to_collision_s(log, radius_m=1.0, centre_offset_m=0.0) == pytest.approx(
        (48.5 - 2.0) / 15.0)
    # defaults: discs of half-width 1.16 m on the body centres 1.3 m ahead of the rear axles
    assert M.DEFAULT_TTC_RADIUS_M == pytest.approx(1.16)
    expected = (48.5 - 2 * 1.3 - 2 * 1.16) / 15.0
    assert M.min_time_to_collision_s(log) == pytest.approx(expected)
    assert M.episode_metrics(log)["min_ttc_s"] == pytest.approx(expected)
    ttc = M.time_to_collision_s(log.arrays()["ego"], log.arrays()["agents"], radius_m=1.0,
                                centre_offset_m=0.0)
    np.testing.assert_allclose(ttc[:, 0], [(50 - 2) / 15, (48.5 - 2) / 15])


def test_rear_end_ttc_and_overlap():
    # ego 10 m/s behind a leader at 4 m/s, 20 m ahead: closing 6 m/s
    log = make_log(STRAIGHT, [[0.0, 0.0, 10.0, 0.0]], agents=[[[20.0, 0.0, 0.0, 4.0]]], n_agents=1)
    assert M.min_time_to_collision_s(log, radius_m=1.0) == pytest.approx((20 - 2) / 6)
    touching = make_log(STRAIGHT, [[0.0, 0.0, 0.0, 0.0]], agents=[[[1.5, 0.0, 0.0, 9.0]]], n_agents=1)
    assert M.min_time_to_collision_s(touching) == 0.0


def test_diverging_and_passing_cars_have_infinite_ttc():
    diverging = make_log(STRAIGHT, [[0.0, 0.0, 5.0, 0.0], [0.5, 0.0, 5.0, 0.0]],
                         agents=[[[-20.0, 0.0, np.pi, 5.0]], [[-20.5, 0.0, np.pi, 5.0]]], n_agents=1)
    assert M.min_time_to_collision_s(diverging) == math.inf
    # oncoming in the adjacent lane (3.5 m): closing, but the 1.16 m discs pass 1.18 m apart
    passing = make_log(STRAIGHT, [[0.0, 0.0, 10.0, 0.0]], agents=[[[40.0, 3.5, np.pi, 10.0]]],
                       n_agents=1)
    assert M.min_time_to_collision_s(passing) == math.inf
    # the same with a combined disc larger than the lane offset: touches
    assert M.min_time_to_collision_s(passing, radius_m=2.0, centre_offset_m=0.0) == pytest.approx(
        (40 - math.sqrt(16 - 3.5**2)) / 20)
    same_speed = make_log(STRAIGHT, [[0.0, 0.0, 5.0, 0.0]], agents=[[[10.0, 0.0, 0.0, 5.0]]], n_agents=1)
    assert M.min_time_to_collision_s(same_speed) == math.inf


def test_no_agents_gives_inf_ttc():
    log = make_log(STRAIGHT, [[0.0, 0.0, 5.0, 0.0]] * 3)
    assert log.arrays()["agents"].shape == (3, 0, 4)
    assert M.min_time_to_collision_s(log) == math.inf


def test_min_over_several_agents():
    agents = [[[40.0, 0.0, np.pi, 0.0], [0.0, 10.0, -np.pi / 2, 4.0], [-30.0, 0.0, 0.0, 1.0]]]
    log = make_log(STRAIGHT, [[0.0, 0.0, 0.0, 0.0]], agents=agents, n_agents=3)
    # car 1 drives down onto the standing ego: 10 - 4 t = 2
    assert M.min_time_to_collision_s(log, radius_m=1.0, centre_offset_m=0.0) == pytest.approx(2.0)


# -- episode-level bookkeeping -------------------------------------------------------------
def test_collisions_and_counters():
    contacts = [Contact(1.0, 3, "car0", "vehicle", 1.0, 0.0),
                Contact(1.5, 7, "cone", "static", 2.0, 0.0),
                Contact(2.0, 3, "car0", "vehicle", 3.0, 0.0),
                Contact(2.5, 4, "car1", "vehicle", 4.0, 0.0)]
    log = make_log(STRAIGHT, [[0.0, 0.0, 0.0, 0.0]] * 4, contacts=contacts, completion=0.8,
                   end_reason="collision", tick_s=[0.001, 0.002, 0.003, 0.010])
    log.gap_m[:] = [5.0, 1.2, 0.0, 0.7]
    m = M.episode_metrics(log, {"nmpc_fallbacks": 3, "profile_fallbacks": 1.0, "passes_aborted": 2})
    assert tuple(m) == M.METRIC_KEYS
    assert m["collisions"] == 3 and isinstance(m["collisions"], int)
    assert m["static_collisions"] == 1  # the cone: counted apart from N_C
    assert m["completion_pct"] == pytest.approx(80.0)
    assert m["route_completed"] is False
    assert m["min_gap_m"] == 0.0
    assert (m["nmpc_fallbacks"], m["planner_fallbacks"], m["profile_fallbacks"]) == (3, 0, 1)
    assert (m["passes_completed"], m["passes_aborted"]) == (0, 2)
    assert m["tick_ms_median"] == pytest.approx(2.5)
    assert m["tick_ms_p95"] == pytest.approx(3.0 + 0.85 * 7.0)
    done = make_log(STRAIGHT, [[0.0, 0.0, 0.0, 0.0]], completion=1.0, end_reason="route_completed")
    md = M.episode_metrics(done)
    assert md["route_completed"] is True and md["completion_pct"] == pytest.approx(100.0)
    assert (md["collisions"], md["nmpc_fallbacks"], md["planner_fallbacks"]) == (0, 0, 0)


def test_metric_keys_follow_the_spec():
    assert M.METRIC_KEYS == (
        "collisions", "static_collisions", "e_ct_m", "e_phi_rad", "e_heading_rad", "e_a_mps2",
        "e_delta_rad", "completion_pct", "route_completed", "min_gap_m", "min_ttc_s", "nmpc_fallbacks",
        "planner_fallbacks", "profile_fallbacks", "passes_completed", "passes_aborted", "tick_ms_median",
        "tick_ms_p95")
    assert M.SERIES_KEYS == ("e_ct", "e_phi", "e_a", "e_delta")


def test_empty_and_single_tick_logs():
    empty = make_log(STRAIGHT, [])
    ser = M.series(empty)
    assert all(ser[k].shape == (0,) for k in M.SERIES_KEYS)
    m = M.episode_metrics(empty)
    assert tuple(m) == M.METRIC_KEYS
    assert math.isnan(m["e_ct_m"]) and math.isnan(m["e_a_mps2"]) and math.isnan(m["tick_ms_p95"])
    assert m["min_ttc_s"] == math.inf and m["min_gap_m"] == math.inf and m["collisions"] == 0
    assert M.series(empty, cross_track="polynomial")["e_ct"].shape == (0,)

    one = make_log(STRAIGHT, [[3.0, 0.2, 4.0, 0.1]], commands=[(6.0, 0.05)])
    s1 = M.series(one)
    assert s1["e_a"].tolist() == [0.0] and s1["e_delta"].tolist() == [0.0]
    assert s1["e_ct"][0] == pytest.approx(0.2)
    m1 = M.episode_metrics(one)
    assert m1["e_ct_m"] == pytest.approx(0.2) and math.isnan(m1["e_delta_rad"])
    assert m1["e_phi_rad"] == pytest.approx(0.1 + 4.0 / 2.6 * 0.05)


def test_long_episode_is_vectorised_in_blocks():
    # more tick x segment pairs than one projection block holds: same answer as a small block
    x = np.arange(0.0, 2000.0, 0.5)
    route = np.stack([x, np.zeros_like(x)], 1)
    xs = np.linspace(0.0, 1999.0, 600)
    ys = np.sin(xs / 50.0)
    log = make_log(route, [[a, b, 5.0, 0.0] for a, b in zip(xs, ys)])
    np.testing.assert_allclose(M.series(log)["e_ct"], ys, atol=1e-12)
