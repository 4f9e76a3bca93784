"""Routes (arc length, projection, curvature), speed profiles and the traffic controllers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_pybullet.layout import Layout, Road
from sim_pybullet.route import Polyline, Route, resample, wrap_angle
from sim_pybullet.state import EgoState
from sim_pybullet.traffic import LqrPathFollower, SpeedProfile, TrafficAgent
from sim_pybullet.vehicle import VehicleParams
from sim_pybullet.world import World

L = VehicleParams().wheelbase_m


def arc_route(R: float, sweep_rad: float, spacing_m: float = 0.5, ccw: bool = True) -> Route:
    """Circle arc of radius R about the origin starting at (R, 0)."""
    n = int(np.ceil(R * sweep_rad / spacing_m)) + 1
    a = np.linspace(0.0, sweep_rad, n) * (1 if ccw else -1)
    return Route(np.stack([R * np.cos(a), R * np.sin(a)], 1))


# -- Route -------------------------------------------------------------------------------------
def test_arc_length_of_straight_and_arc():
    r = Route.from_waypoints(np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 40.0]]))
    assert r.length_m == pytest.approx(70.0)
    assert np.all(np.diff(r.s) > 0)
    R = 20.0
    arc = arc_route(R, np.pi / 2)
    # A chord polyline is slightly shorter than the arc: 1 - sinc-like error ~ (ds/R)^2 / 24.
    assert arc.length_m == pytest.approx(R * np.pi / 2, rel=1e-4)
    np.testing.assert_allclose(arc.point_at(arc.length_m), [0.0, R], atol=1e-9)
    np.testing.assert_allclose(r.point_at(45.0), [30.0, 15.0], atol=1e-9)
    np.testing.assert_allclose(r.point_at(-5.0), [0.0, 0.0])  # clamps at the ends
    np.testing.assert_allclose(r.point_at(1e3), [30.0, 40.0])


def test_project_lateral_sign_positive_left():
    r = Route.from_waypoints(np.array([[0.0, 0.0], [50.0, 0.0]]))  # heading +x: left is +y
    left = r.project(np.array([12.3, 1.5]))
    right = r.project(np.array([20.0, -2.0]))
    assert left.s_m == pytest.approx(12.3) and left.lateral_m == pytest.approx(1.5)
    assert right.s_m == pytest.approx(20.0) and right.lateral_m == pytest.approx(-2.0)
    assert left.heading_rad == pytest.approx(0.0)
    # Reversed direction (heading -x): +y is now on the right.
    back = Route(r.points[::-1].copy())
    p = back.project(np.array([12.3, 1.5]))
    assert p.lateral_m == pytest.approx(-1.5) and p.s_m == pytest.approx(50.0 - 12.3)
    assert abs(wrap_angle(p.heading_rad - np.pi)) < 1e-9


def test_signed_distances_match_project():
    rng = np.random.default_rng(3)
    route = arc_route(25.0, np.pi)  # inside the circle is left of a counter-clockwise arc
    a = rng.uniform(0.1, np.pi - 0.1, 200)
    rad = rng.uniform(15.0, 35.0, 200)
    xy = np.stack([rad * np.cos(a), rad * np.sin(a)], 1)
    d = route.signed_distances(xy)
    lat = np.array([route.project(q).lateral_m for q in xy])
    # They differ only in the wedge outside a vertex, where project() keeps the normal
    # component and signed_distances() the full distance: d * (1 - cos(turn / 2)) ~ 1 mm here.
    np.testing.assert_allclose(d, lat, atol=2e-3)
    # Both agree with the exact geometry of the circle: R - |xy| (positive inside = left),
    # up to the chord sag ds^2 / (8 R) = 1.25 mm of the 0.5 m polyline.
    np.testing.assert_allclose(d, 25.0 - rad, atol=3e-3)


def test_curvature_of_circle_arc():
    for R, ccw in [(30.0, True), (12.0, False)]:
        route = arc_route(R, 1.5 * np.pi, ccw=ccw)
        k = 10  # skip the smoothing window's ends
        inner = route.curvature[k:-k]
        np.testing.assert_allclose(inner, (1 if ccw else -1) / R, rtol=0.02)
        assert route.project(route.point_at(route.length_m / 2)).curvature_1pm == \
            pytest.approx((1 if ccw else -1) / R, rel=0.02)
    straight = Route.from_waypoints(np.array([[0.0, 0.0], [40.0, 30.0]]))
    np.testing.assert_allclose(straight.curvature, 0.0, atol=1e-9)


def test_route_rejects_bad_points():
    with pytest.raises(ValueError):
        Route(np.array([[0.0, 0.0]]))
    with pytest.raises(ValueError):
        Route(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]))


def test_pose_extends_the_route_straight_beyond_its_ends():
    r = arc_route(20.0, np.pi / 2)
    s = np.array([-3.0, 0.0, 7.5, r.length_m, r.length_m + 4.0])
    x, y, h = r.pose(s)
    np.testing.assert_array_equal(np.stack([x, y], -1)[1:4], r.point_at(s[1:4]))
    np.testing.assert_array_equal(h, r.heading_at(s))
    np.testing.assert_allclose([x[0], y[0]], r.points[0] - 3.0 * np.array([np.cos(h[0]), np.sin(h[0])]))
    np.testing.assert_allclose([x[-1], y[-1]], r.points[-1] + 4.0 * np.array([np.cos(h[-1]), np.sin(h[-1])]))


def test_polyline_of_one_point_and_resampling():
    one = Polyline(np.array([[1.0, 2.0]]))
    assert one.length_m == 0.0 and one.heading.tolist() == [0.0] and one.curvature.tolist() == [0.0]
    np.testing.assert_array_equal(one.point_at(5.0), [1.0, 2.0])
    assert one.project(np.array([4.0, 6.0])).lateral_m == pytest.approx(5.0)
    assert isinstance(Route.from_waypoints(np.array([[0.0, 0.0], [1.0, 0.0]])), Polyline)
    pts = resample(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]]), 2.0)
    assert len(pts) == 9 and np.array_equal(pts[[0, -1]], [[0.0, 0.0], [10.0, 5.0]])
    with pytest.raises(ValueError):
        Polyline(np.zeros((0, 2)))


# -- SpeedProfile -------------------------------------------------------------------------------
def trapezoid_distance(profile: SpeedProfile, t_end: float, n: int = 20001) -> float:
    t = np.linspace(0.0, t_end, n)
    v = profile.speed(t)
    return float(np.sum(np.diff(t) * (v[1:] + v[:-1]) / 2))


def test_speed_profile_distance_examples():
    const = SpeedProfile.constant(7.0)
    assert const.distance(3.0) == pytest.approx(21.0)
    ramp = SpeedProfile.ramp(2.0, 8.0, 2.0, t_start_s=1.0)  # 2 m/s for 1 s, to 8 m/s over 3 s
    assert ramp.distance(1.0) == pytest.approx(2.0)
    assert ramp.distance(4.0) == pytest.approx(2.0 + 15.0)
    assert ramp.distance(6.0) == pytest.approx(17.0 + 16.0)
    assert ramp.distance(-1.0) == pytest.approx(0.0)
    np.testing.assert_allclose(ramp.distance(np.array([1.0, 4.0])), [2.0, 17.0])
    with pytest.raises(ValueError):
        SpeedProfile((0.0, 1.0, 1.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError):
        SpeedProfile((0.5,), (1.0,))


@settings(max_examples=60, deadline=None)
@given(dts=st.lists(st.floats(0.05, 10.0), min_size=0, max_size=6),
       data=st.data(), t_frac=st.floats(0.0, 1.3))
def test_speed_profile_distance_is_integral_of_speed(dts, data, t_frac):
    t = np.concatenate([[0.0], np.cumsum(dts)])
    v = data.draw(st.lists(st.floats(0.0, 30.0), min_size=len(t), max_size=len(t)))
    profile = SpeedProfile(tuple(float(x) for x in t), tuple(v))
    t_end = max(float(t[-1]), 1.0) * t_frac
    # Trapezoid on a fine grid: exact at knots on the grid, O(dt^2 * dv) off them.
    assert float(profile.distance(t_end)) == pytest.approx(trapezoid_distance(profile, t_end),
                                                           rel=1e-4, abs=1e-3)


# -- Controllers in the world -----------------------------------------------------------------
def test_lqr_gains_positive_and_stabilising():
    f = LqrPathFollower(L)
    for v in (1.0, 5.0, 8.0, 15.0, 25.0):
        k = f.gains(v)
        assert k.shape == (2,) and np.all(k > 0), f"gains at {v} m/s: {k}"
        # Closed loop of the model the gains were designed on: both poles in the left half-plane.
        A = np.array([[0.0, v], [0.0, 0.0]])
        B = np.array([[0.0], [v / L]])
        assert np.all(np.linalg.eigvals(A - B @ k[None, :]).real < 0)


# Offsets of 1 m and more saturate the 0.7 rad/s steering-rate limit unless the steering cost
# grows with speed; with a constant cost the loop diverged (12 m off after 10 s from 1 m).
@pytest.mark.parametrize("offset_m", [0.3, 1.0, 2.0])
def test_lqr_follower_converges_to_offset_lane(offset_m):
    road = Road("r", (0.0, 0.0), 0.0, 200.0)
    route = road.lane_route(0)  # y = -1.75 m
    with World(Layout(roads=[road])) as world:
        car = world.add_vehicle(EgoState(0.0, -1.75 + offset_m, 8.0, 0.0))  # left of the lane
        follower = LqrPathFollower(L, dt_s=world.control_dt_s)
        lateral = []
        for _ in range(100):  # 10 s
            s = car.state()
            car.set_command(follower.command(s, route, 8.0))
            world.step()
            after = car.state()
            lateral.append(route.project(np.array([after.x_m, after.y_m])).lateral_m)
        lateral = np.array(lateral)
        assert lateral[0] > 0.5 * offset_m  # starts on the left
        assert abs(lateral[-1]) < 0.1, f"lateral error after 10 s: {lateral[-1]:.3f} m"
        assert np.abs(lateral[-20:]).max() < 0.1  # settled, not passing through 0
        assert lateral.min() > -0.5 * offset_m  # no large overshoot
        assert after.v_mps == pytest.approx(8.0, abs=0.3)


# Spawned at the profile's speed, as ScenarioBuilder does, and a standing start on a ramp, as
# the crossing car does. (A step from 0 to a constant 9 m/s winds the PI integrator up to its
# clip and overshoots by 0.55 m/s at 5 s: no scenario does that.)
@pytest.mark.parametrize("v0, profile", [(9.0, SpeedProfile.constant(9.0)),
                                         (0.0, SpeedProfile.ramp(0.0, 9.0, 3.0, t_start_s=0.5))])
def test_traffic_agent_holds_profile_speed(v0, profile):
    road = Road("r", (0.0, 0.0), 0.0, 300.0)
    route = road.lane_route(-1, reverse=True)  # opposite-direction lane, heading -x
    with World(Layout(roads=[road])) as world:
        p0 = route.point_at(0.0)
        car = world.add_vehicle(EgoState(float(p0[0]), float(p0[1]), v0, float(route.heading_at(0.0))))
        agent = TrafficAgent(car, route, profile, LqrPathFollower(L, dt_s=world.control_dt_s))
        speeds, lateral = [], []
        for _ in range(100):  # 10 s
            agent.update(world.time_s)
            world.step()
            s = car.state()
            speeds.append(s.v_mps)
            lateral.append(route.project(np.array([s.x_m, s.y_m])).lateral_m)
        t = np.arange(1, 101) * world.control_dt_s
        late = np.array(speeds)[t >= 5.0]
        assert np.all(np.abs(late - 9.0) < 0.3), f"speed {late.min():.2f}..{late.max():.2f}"
        assert np.abs(lateral).max() < 0.2
        # It really drove the route, toward -x, about as far as the profile says.
        travelled = p0[0] - s.x_m
        assert travelled == pytest.approx(float(profile.distance(t[-1])), rel=0.05)


def test_traffic_agent_stops_at_route_end():
    road = Road("r", (0.0, 0.0), 0.0, 40.0)
    route = road.lane_route(0)
    with World(Layout(roads=[road])) as world:
        p0 = route.point_at(0.0)
        car = world.add_vehicle(EgoState(float(p0[0]), float(p0[1]), 6.0, 0.0))
        agent = TrafficAgent(car, route, SpeedProfile.constant(6.0), LqrPathFollower(L, dt_s=world.control_dt_s))
        for _ in range(120):
            agent.update(world.time_s)
            world.step()
        s = car.state()
        assert abs(s.v_mps) < 0.05
        # Stops near the end: set to 0 at length - 1 m, then brakes at 6 m/s^2 (3 m from 6 m/s).
        assert route.length_m - 1.0 <= route.project(np.array([s.x_m, s.y_m])).s_m <= route.length_m + 4.0


def test_planned_xy_follows_profile_distance():
    route = Route.from_waypoints(np.array([[0.0, 0.0], [100.0, 0.0]]))
    agent = TrafficAgent(None, route, SpeedProfile.ramp(0.0, 10.0, 2.0), LqrPathFollower(L))  # type: ignore[arg-type]
    xy = agent.planned_xy(np.array([0.0, 5.0, 7.0]), s0_m=3.0)
    np.testing.assert_allclose(xy, [[3.0, 0.0], [28.0, 0.0], [48.0, 0.0]], atol=1e-9)
