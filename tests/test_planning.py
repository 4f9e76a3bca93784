"""Planning: the Ackermann model, trajectories, DWA, the temporal planner, the EKF and TOPP-RA
profiles. Physics and numbers; the whole file runs in well under 30 s."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from observenet.dynamics import VehicleLimits, ackermann_step, arc_rollout, ramp, rollout
from observenet.perception.grid import GridSpec, rasterise_footprints
from observenet.planning.dwa import (DWAConfig, DWAPlanner, ReferencePath, StatePrior, footprint_discs, frame_weights,
                                     obstacle_distance_field)
from observenet.planning.ekf import AckermannEKF, EKFConfig
from observenet.planning.profile import ProfileConfig, SpeedProfiler
from observenet.planning.temporal import TemporalPlanner, steering_from_states
from observenet.planning.trajectory import Trajectory

LIM = VehicleLimits()
SPEC = GridSpec()


# -- helpers ------------------------------------------------------------------------------------
def box(x_m: float, y_m: float, phi_rad: float, length_m: float = 4.5, width_m: float = 2.32,
        centre_offset_m: float = 1.3) -> np.ndarray:
    """(4, 2) corners of a vehicle body whose rear axle is at (x, y) heading phi."""
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    hl, hw = length_m / 2, width_m / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]) + [centre_offset_m, 0.0]
    return np.array([x_m, y_m]) + local @ np.array([[c, s], [-s, c]])


def overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex (4, 2) rectangles."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def ego_boxes(traj: Trajectory) -> list[np.ndarray]:
    return [box(x, y, phi) for x, y, _, phi in traj.states]


def straight_path(length_m: float = 80.0, y_m: float = 0.0) -> np.ndarray:
    x = np.arange(-10.0, length_m, 0.5)
    return np.stack([x, np.full_like(x, y_m)], -1)


def check_dynamics(traj: Trajectory, tol: float = 1e-6) -> None:
    """Speed, acceleration, steering and steering rate of a planned trajectory within LIM."""
    dt = np.diff(traj.t_s)
    acc = np.diff(traj.v_mps) / dt
    assert acc.max() <= LIM.max_accel_mps2 + tol
    assert acc.min() >= -LIM.max_decel_mps2 - tol
    assert traj.delta_rad is not None
    assert np.abs(traj.delta_rad).max() <= LIM.max_steer_rad + tol
    assert np.abs(np.diff(traj.delta_rad) / dt).max() <= LIM.max_steer_rate_radps + tol


# -- dynamics -----------------------------------------------------------------------------------
def test_vehicle_limits_are_the_simulators():
    import sim_pybullet.state
    from sim_pybullet.vehicle import VehicleParams

    assert VehicleLimits is sim_pybullet.state.VehicleLimits  # one definition, re-exported
    assert VehicleLimits.from_params(VehicleParams()) == VehicleLimits()
    assert DWAPlanner(limits=VehicleParams()).disc_radius_m == DWAPlanner().disc_radius_m


def test_reference_path_is_a_polyline():
    from sim_pybullet.route import Polyline, Route

    xy = np.stack([np.linspace(0.0, 40.0, 9), 0.1 * np.linspace(0.0, 40.0, 9) ** 1.5], -1)
    path, route = ReferencePath(xy, 2.0), Route.from_waypoints(xy, 2.0)
    assert isinstance(path, Polyline)
    np.testing.assert_array_equal(path.points, route.points)  # the same resampling
    np.testing.assert_array_equal(path.s, route.s)
    q = np.array([17.0, 6.0])
    assert path.project(q) == route.project(q)
    one = ReferencePath(np.array([[3.0, 4.0], [np.nan, 0.0]]))
    assert one.length_m == 0.0 and one.project(np.zeros(2)).s_m == 0.0
    assert one.distance(np.zeros((1, 2)))[0] == pytest.approx(5.0)


def test_rk4_step_drives_the_analytic_circle():
    delta, v, L = 0.3, 7.0, LIM.wheelbase_m
    radius = L / math.tan(delta)
    n = 400
    period = 2 * math.pi * radius / v
    z = rollout(np.array([0.0, 0.0, v, 0.0]), np.zeros(n), np.full(n, delta), period / n, L)
    # A left turn from the origin heading +x circles the centre (0, R).
    r = np.hypot(z[:, 0], z[:, 1] - radius)
    assert np.abs(r - radius).max() < 1e-6 * radius
    assert np.allclose(z[:, 2], v)
    assert z[-1, 3] == pytest.approx(2 * math.pi, rel=1e-9)
    assert np.hypot(*z[-1, :2]) < 1e-6  # back at the start after one period


def test_step_straight_line_with_acceleration_and_batch_shapes():
    states = np.zeros((5, 3, 4))
    states[..., 2] = 4.0
    states[..., 3] = 0.7
    out = states
    for _ in range(20):
        out = ackermann_step(out, 1.5, 0.0, 0.1, LIM.wheelbase_m)
    t = 2.0
    dist = 4.0 * t + 0.5 * 1.5 * t ** 2
    assert out.shape == (5, 3, 4)
    assert np.allclose(out[..., 0], dist * math.cos(0.7))
    assert np.allclose(out[..., 1], dist * math.sin(0.7))
    assert np.allclose(out[..., 2], 4.0 + 1.5 * t)
    assert np.allclose(out[..., 3], 0.7)


def test_arc_rollout_matches_rk4_for_piecewise_constant_inputs():
    rng = np.random.default_rng(3)
    dt = 0.1
    delta = np.repeat(rng.uniform(-0.4, 0.4, 6), 5)
    accel = np.repeat(rng.uniform(-2.0, 2.0, 6), 5)
    z0 = np.array([1.0, -2.0, 8.0, 0.4])
    ref = rollout(z0, accel, delta, dt, LIM.wheelbase_m, substeps=20)
    v = np.concatenate([[8.0], 8.0 + np.cumsum(accel * dt)])
    ds = v[:-1] * dt + 0.5 * accel * dt ** 2
    arc = arc_rollout(z0, ds, np.tan(delta) / LIM.wheelbase_m, v)
    assert np.abs(arc - ref).max() < 1e-6


def test_ramp_speed_and_distance_closed_form():
    t = np.linspace(0.0, 3.0, 31)
    v, s = ramp(10.0, np.array([4.0, 13.0]), t, 3.0, 6.0)
    assert v[0, 10] == pytest.approx(4.0) and v[0, 5] == pytest.approx(7.0)
    assert v[1, 10] == pytest.approx(13.0) and v[1, -1] == pytest.approx(13.0)
    # Distance = trapezoid integral of the piecewise-linear speed.
    trap = np.concatenate([np.zeros((2, 1)), np.cumsum((v[:, 1:] + v[:, :-1]) / 2 * 0.1, axis=1)], axis=1)
    assert np.allclose(s, trap)


# -- trajectory ---------------------------------------------------------------------------------
def test_trajectory_frames_round_trip_and_unwrapped_sampling():
    t = np.array([0.0, 1.0, 2.0])
    z = np.array([[0.0, 0.0, 5.0, 3.0], [5.0, 0.5, 5.0, -3.0], [10.0, 1.0, 5.0, -2.9]])
    tr = Trajectory(t, z, np.array([0.0, 0.1, 0.2]))
    pose = (10.0, -4.0, 1.2)
    world = tr.to_world(pose)
    assert world.frame == "world"
    back = world.to_frame(pose)
    assert np.allclose(back.states, tr.states)
    # Heading 3.0 -> -3.0 rad is a 0.28 rad turn through pi, not 6 rad the other way.
    mid = tr.sample([0.5])
    assert abs(mid.phi_rad[0] - (3.0 + (2 * math.pi - 6.0) / 2)) < 1e-9
    assert mid.delta_rad[0] == pytest.approx(0.05)
    held = tr.sample([-1.0, 5.0])
    assert np.allclose(held.xy, [[0.0, 0.0], [10.0, 1.0]])
    with pytest.raises(ValueError):
        Trajectory(np.array([0.0, 0.0]), z[:2])


# -- DWA ----------------------------------------------------------------------------------------
def test_footprint_discs_cover_the_body():
    offsets, radius = footprint_discs(LIM, 3)
    corners = box(0.0, 0.0, 0.0)
    xs = np.linspace(corners[:, 0].min(), corners[:, 0].max(), 60)
    ys = np.linspace(corners[:, 1].min(), corners[:, 1].max(), 30)
    px, py = np.meshgrid(xs, ys)
    d = np.min(np.hypot(px[..., None] - offsets, py[..., None]), axis=-1)
    assert d.max() <= radius + 1e-9


def test_distance_field_measures_to_the_cell_edge():
    grid = np.zeros(SPEC.shape, np.uint8)
    grid[40, 70] = 1
    d = obstacle_distance_field(grid, SPEC)
    assert d[40, 70] == pytest.approx(-0.4)
    assert d[40, 73] == pytest.approx(3 * 0.8 - 0.4, abs=1e-4)
    assert obstacle_distance_field(np.zeros(SPEC.shape), SPEC).min() > 100


NO_ROAD = DWAConfig(road_right_m=None, road_left_m=None)


def test_dwa_goes_straight_on_an_empty_grid():
    res = DWAPlanner(NO_ROAD).plan(10.0, np.zeros(SPEC.shape, np.uint8), straight_path())
    assert not res.fallback and res.n_feasible == len(res.samples)
    assert abs(res.delta_target_rad) < 0.02
    assert np.abs(res.trajectory.states[:, 1]).max() < 0.1
    assert res.v_target_mps == pytest.approx(10.0)
    assert res.candidates.shape == (len(res.samples), DWAConfig().n_steps + 1, 4)
    check_dynamics(res.trajectory)


def test_signed_path_distance_is_negative_on_the_right():
    path = ReferencePath(straight_path())
    d = path.distance(np.array([[10.0, 2.0], [10.0, -3.0], [30.0, 0.0]]), signed=True)
    assert d == pytest.approx([2.0, -3.0, 0.0], abs=1e-4)
    assert path.distance(np.array([[10.0, -3.0]])) == pytest.approx([3.0], abs=1e-4)


def test_dwa_rejects_exactly_the_candidates_whose_body_crosses_a_kerb():
    cfg = DWAConfig(road_right_m=3.25, road_left_m=6.75)
    planner = DWAPlanner(cfg)
    res = planner.plan(10.0, np.zeros(SPEC.shape, np.uint8), straight_path())
    idx = planner._path_idx
    y = res.candidates[:, idx, 1]  # straight path along x: the lateral offset is y
    hw = LIM.width_m / 2
    on_road = ((y - hw).min(axis=1) >= -3.25) & ((y + hw).max(axis=1) <= 6.75)
    assert 0 < on_road.sum() < len(on_road)  # hard right turns leave a 3.25 m half-road in 3 s
    np.testing.assert_array_equal(res.feasible, on_road)
    assert abs(res.delta_target_rad) < 0.02 and not res.fallback
    # The same grid without the road: every candidate feasible.
    assert DWAPlanner(NO_ROAD).plan(10.0, np.zeros(SPEC.shape, np.uint8), straight_path()).feasible.all()


def test_a_closer_left_kerb_rejects_the_candidates_whose_body_crosses_it():
    # A car parked 20 m ahead in the lane: the DWA swerves left around it; with a left kerb
    # 2.25 m from the path (0.5 m past a 3.5 m lane's centre line) no feasible candidate's
    # body crosses it, and the far swerve is gone. A kerb beyond road_left_m changes nothing.
    planner = DWAPlanner()
    grid = rasterise_footprints(box(20.0, 0.0, 0.0)[None], (0, 0, 0), SPEC)
    free = planner.plan(10.0, grid, straight_path())
    kept = planner.plan(10.0, grid, straight_path(), left_kerb_m=2.25)
    y = lambda res: res.candidates[res.feasible][:, planner._path_idx, 1]  # noqa: E731
    hw = LIM.width_m / 2
    assert (y(free) + hw).max() > 2.25 + 0.5 and (y(kept) + hw).max() <= 2.25 + 1e-9
    assert kept.trajectory.states[:, 1].max() + hw <= 2.25 + 1e-9
    assert not kept.fallback and kept.feasible.sum() < free.feasible.sum()
    wide = planner.plan(10.0, grid, straight_path(), left_kerb_m=9.0)
    np.testing.assert_array_equal(wide.feasible, free.feasible)
    assert wide.best_index == free.best_index


def test_dwa_beyond_the_kerb_may_drive_back_but_not_further_out():
    # The ego already 4 m right of the path (its body beyond the 3.25 m kerb): not a fallback,
    # and no candidate ends further right than the start.
    res = DWAPlanner().plan(np.array([0.0, -4.0, 10.0, 0.0]), np.zeros(SPEC.shape, np.uint8), straight_path())
    assert not res.fallback
    y = res.candidates[res.feasible][:, DWAPlanner()._path_idx, 1]
    assert y.min() >= -4.0 - DWAConfig().escape_tolerance_m - 1e-6
    assert res.trajectory.states[-1, 1] > -4.0


def test_dwa_at_the_kerb_heading_out_may_still_stop_or_turn_back():
    # Body edge on the 3.75 m kerb, heading 0.25 rad outward at 1 m/s: even stopping moves the
    # body a few mm further out, so with the kerb where it is every candidate is off the road.
    start = np.array([0.0, -(3.75 - LIM.width_m / 2), 1.0, -0.25])
    grid = np.zeros(SPEC.shape, np.uint8)
    y_all = DWAPlanner().plan(start, grid, straight_path()).candidates[:, DWAPlanner()._path_idx, 1]
    assert ((y_all - LIM.width_m / 2).min(axis=1) < -3.75).all()
    res = DWAPlanner().plan(start, grid, straight_path())
    assert not res.fallback
    y = res.candidates[res.feasible][:, DWAPlanner()._path_idx, 1] - LIM.width_m / 2
    excursion = LIM.wheelbase_m / math.tan(LIM.max_steer_rad) * (1 - math.cos(0.25))  # a turn back needs it
    assert y.min() >= -3.75 - DWAConfig().escape_tolerance_m - excursion - 1e-6


def test_dwa_stopped_beyond_the_kerb_heading_out_can_drive_back():
    # rear_passby: the ego stopped 3.9 m right of its path, heading 0.31 rad toward the
    # roadside. Every forward way back first moves the body further out, by up to
    # R_min (1 - cos 0.31) = 0.23 m: with the bare 0.1 m tolerance only standing still was
    # feasible, and the ego stood there until the episode timed out.
    start = np.array([0.0, -3.93, 0.0, -0.31])
    res = DWAPlanner().plan(start, np.zeros(SPEC.shape, np.uint8), straight_path())
    assert not res.fallback and res.v_target_mps > 0 and res.delta_target_rad > 0.2
    r_min = LIM.wheelbase_m / math.tan(LIM.max_steer_rad)
    y = res.candidates[res.feasible][:, DWAPlanner()._path_idx, 1]
    assert y.min() >= -3.93 - DWAConfig().escape_tolerance_m - r_min * (1 - math.cos(0.31)) - 1e-6
    # Heading back toward the road, the tolerance is the bare one.
    back = DWAPlanner().plan(np.array([0.0, -3.93, 0.0, 0.31]), np.zeros(SPEC.shape, np.uint8), straight_path())
    y = back.candidates[back.feasible][:, DWAPlanner()._path_idx, 1]
    assert y.min() >= -3.93 - DWAConfig().escape_tolerance_m - 1e-6


def test_dwa_closer_than_the_margin_to_a_wall_drives_on_without_getting_closer():
    # A wall along the path whose cells' edge is 1.5 m right of the axle line: the 1.38 m discs
    # clear it by 0.12 m, inside the 0.3 m margin, though the 1.16 m half-body does not touch it.
    grid = np.zeros(SPEC.shape, np.uint8)
    rows, cols = SPEC.xy_to_cell(np.stack([np.arange(-20.0, 60.0, 0.4), np.full(200, -1.9)], 1))
    grid[rows, cols] = 1
    planner = DWAPlanner(NO_ROAD)
    field = planner.distance_field(grid)
    start = np.array([0.0, 0.0, 3.0, 0.0])
    c0 = planner._start_clearance(start, field[None], np.array([0.0]), 0.0)
    assert 0.0 < c0 < DWAConfig().collision_margin_m
    res = planner.plan(start, grid, straight_path())
    assert not res.fallback and res.v_target_mps > 0
    assert res.clearance_m[res.best_index] >= c0 - DWAConfig().escape_tolerance_m
    assert res.clearance_m[res.best_index] < DWAConfig().collision_margin_m  # accepted within the margin


def test_dwa_never_samples_faster_than_the_speed_cap():
    cfg = DWAConfig(max_speed_ratio=1.1)
    res = DWAPlanner(cfg).plan(9.5, np.zeros(SPEC.shape, np.uint8), straight_path(), target_speed_mps=8.0)
    assert res.samples[:, 0].max() == pytest.approx(9.5)  # above the 8.8 m/s cap: hold, no faster
    res = DWAPlanner(cfg).plan(7.0, np.zeros(SPEC.shape, np.uint8), straight_path(), target_speed_mps=8.0)
    assert res.samples[:, 0].max() == pytest.approx(8.8)
    with pytest.raises(ValueError, match="max_speed_ratio"):
        DWAConfig(max_speed_ratio=0.9)
    with pytest.raises(ValueError, match="road_left_m"):
        DWAConfig(road_left_m=-1.0)


@pytest.mark.parametrize("v0", [6.0, 10.0, 14.0])
def test_dwa_avoids_a_static_box_on_the_path(v0):
    obstacle = box(20.0, 0.0, 0.0)
    grid = rasterise_footprints(obstacle[None], (0.0, 0.0, 0.0), SPEC)
    res = DWAPlanner().plan(v0, grid, straight_path())
    assert not any(overlap(b, obstacle) for b in ego_boxes(res.trajectory))
    # It did something about it: swerved by at least a body width or stopped short.
    swerved = np.abs(res.trajectory.states[:, 1]).max() > 2.0
    stopped = res.trajectory.v_mps[-1] < 0.1
    assert swerved or stopped
    # ... and the straight, constant-speed candidate was rejected.
    straight = np.flatnonzero((np.abs(res.samples[:, 1]) < 1e-9) & (np.abs(res.samples[:, 0] - v0) < 1e-9))
    assert len(straight) == 1 and not res.feasible[straight[0]]
    check_dynamics(res.trajectory)


def test_dwa_brakes_with_steering_held_when_nothing_is_feasible():
    grid = np.zeros(SPEC.shape, np.uint8)
    rows, _ = SPEC.xy_to_cell(np.array([[7.0, 0.0]]))
    grid[rows[0], :] = 1  # a wall across the whole grid 7 m ahead, at 15 m/s: no way out
    res = DWAPlanner().plan(15.0, grid, straight_path(), delta_rad=0.1)
    assert res.fallback and res.n_feasible == 0
    assert np.all(np.isinf(res.costs))
    v = res.trajectory.v_mps
    assert np.allclose(np.diff(v[v > 0]) / 0.1, -LIM.max_decel_mps2)
    assert np.allclose(res.trajectory.delta_rad, 0.1)


def test_dwa_space_time_check_uses_the_field_at_the_candidates_time():
    planner = DWAPlanner()
    path = straight_path()
    obstacle = box(20.0, 0.0, 0.0)
    blocked = planner.distance_field(rasterise_footprints(obstacle[None], (0, 0, 0), SPEC))
    free = planner.distance_field(np.zeros(SPEC.shape))
    # The box is there only from t = 5 s on: at 10 m/s the ego is far past it by then.
    late = planner.plan_in_time(10.0, np.stack([free, free, blocked]), [0.0, 4.9, 5.0], path)
    assert abs(late.delta_target_rad) < 0.02 and late.v_target_mps == pytest.approx(10.0)
    # There from t = 1 s on: the ego meets it at t ~ 1.7 s.
    early = planner.plan_in_time(10.0, np.stack([free, blocked]), [0.0, 1.0], path)
    assert not any(overlap(b, obstacle) for b in ego_boxes(early.trajectory))
    assert abs(early.delta_target_rad) > 0.02 or early.v_target_mps < 10.0


def test_dwa_clearance_matches_a_float64_lookup_of_every_disc():
    """The collision check (float32 headings, discs-first layout, one remap for both frames)
    against the direct evaluation: float64 disc centres, one remap per frame, then the blend."""
    import cv2

    rng = np.random.default_rng(3)
    planner = DWAPlanner()
    grids = (rng.random((3,) + SPEC.shape) > 0.995).astype(np.uint8)
    fields = np.stack([planner.distance_field(g) for g in grids])
    ft = np.array([-0.1, 1.0, 2.5])
    n_s, n_t = 40, planner.config.n_steps + 1
    states = np.stack([rng.uniform(-10, 45, (n_s, n_t)), rng.uniform(-25, 25, (n_s, n_t)),
                       rng.uniform(0, 15, (n_s, n_t)), rng.uniform(-4, 4, (n_s, n_t))], -1)
    t0 = 0.7
    got = planner._min_clearance(states, fields, ft, t0)

    off = planner.disc_offsets_m
    x = states[..., 0, None] + np.cos(states[..., 3])[..., None] * off  # (S, T + 1, D)
    y = states[..., 1, None] + np.sin(states[..., 3])[..., None] * off
    m = SPEC.ego_to_pixel()
    u = np.clip(m[0, 1] * y + m[0, 2], 0, SPEC.shape[1] - 1).astype(np.float32).reshape(n_s, -1)
    v = np.clip(m[1, 0] * x + m[1, 2], 0, SPEC.shape[0] - 1).astype(np.float32)
    i0, i1, w = frame_weights(ft, t0 + planner._t_rel)
    stacked = fields.reshape(-1, SPEC.shape[1])
    look = [cv2.remap(stacked, u, (v + (i * SPEC.shape[0])[None, :, None]).astype(np.float32).reshape(n_s, -1),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(x.shape) for i in (i0, i1)]
    d = look[0] + w[None, :, None] * (look[1] - look[0])
    want = d[:, 1:].min(axis=(1, 2)) - planner.disc_radius_m
    assert np.abs(got - want).max() < 1e-3


def test_path_distance_and_projection_match_a_per_segment_loop():
    rng = np.random.default_rng(4)
    s = np.linspace(0.0, 60.0, 200)
    path = ReferencePath(np.stack([s, 8.0 * np.sin(s / 9.0)], -1), 2.0)
    pts = np.stack([rng.uniform(-5, 65, 300), rng.uniform(-15, 15, 300)], -1)

    def brute(p, lo, hi):
        best = (np.inf, 0.0)
        for j in range(lo, hi - 1):
            a, b = path.points[j], path.points[j + 1]
            t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
            d = float(np.hypot(*(p - a - t * (b - a))))
            if d < best[0]:
                best = (d, path.s[j] + t * np.hypot(*(b - a)))
        return best

    n = len(path.points)
    want = np.array([brute(p, 0, n) for p in pts])
    assert np.abs(path.distance(pts) - want[:, 0]).max() < 2e-5  # float32 distances (the path cost)
    assert np.allclose([path.project(p).s_m for p in pts[:20]], want[:20, 1], atol=1e-9)
    # A window of the path: the segments covering [10 m, 30 m] of arc length.
    lo, hi = int(np.searchsorted(path.s, 10.0, side="right")) - 1, int(np.searchsorted(path.s, 30.0)) + 1
    win = np.array([brute(p, lo, hi)[0] for p in pts])
    assert np.abs(path.distance(pts.reshape(30, 10, 2), 10.0, 30.0) - win.reshape(30, 10)).max() < 2e-5


def test_dwa_steering_is_the_rate_limited_ramp():
    planner = DWAPlanner()
    res = planner.plan(8.0, np.zeros(SPEC.shape, np.uint8), straight_path(), delta_rad=0.1)
    rate = LIM.max_steer_rate_radps
    want, _ = ramp(0.1, res.samples[:, 1], planner._t_rel, rate, rate)
    assert np.allclose(res.candidate_delta, want, atol=1e-12)


# -- temporal planner ---------------------------------------------------------------------------
def crossing_car(t_s: float) -> np.ndarray:
    """A car crossing the path from the left 25 m ahead at 5 m/s, on the path at t = 2 s."""
    return box(25.0, 12.0 - 5.0 * t_s, -math.pi / 2)


def collides_with_crossing_car(traj: Trajectory) -> bool:
    dense = traj.sample(np.arange(0.0, traj.t_s[-1] + 1e-9, 0.05))
    return any(overlap(box(x, y, phi), crossing_car(t)) for t, (x, y, _, phi) in zip(dense.t_s, dense.states))


def test_temporal_planner_reacts_to_an_obstacle_only_the_predictions_contain():
    frame_dt, k = 0.5, 10
    current = rasterise_footprints(crossing_car(0.0)[None], (0, 0, 0), SPEC)
    predicted = np.stack([rasterise_footprints(crossing_car(frame_dt * i)[None], (0, 0, 0), SPEC)
                          for i in range(1, k + 1)]).astype(np.float32)
    path = straight_path()
    dwa = DWAPlanner()
    plain = dwa.plan(10.0, current, path)
    # Plain DWA sees a car beside the road and keeps going: into the car's path at t ~ 2-2.7 s.
    assert abs(plain.delta_target_rad) < 0.02 and plain.v_target_mps == pytest.approx(10.0)
    assert collides_with_crossing_car(plain.trajectory)

    res = TemporalPlanner(dwa=dwa).plan(predicted, path, frame_dt, state=10.0, delta_rad=0.0,
                                        past_grids=current[None])
    assert res.frames.shape == (k, 4) and res.n_fallback == 0
    assert res.desired.t_s[0] == 0.0 and res.desired.t_s[-1] == pytest.approx(k * frame_dt)
    assert np.allclose(res.desired.sample(frame_dt * np.arange(1, k + 1)).states, res.frames)
    assert not collides_with_crossing_car(res.desired)
    at_2s = res.desired.sample([2.0])
    slowed = at_2s.v_mps[0] < 9.0
    swerved = np.abs(res.desired.states[:, 1]).max() > 1.0
    assert slowed or swerved
    check_dynamics(res.desired)


def test_temporal_planner_keeps_static_obstacles_the_predictions_lost():
    obstacle = box(20.0, 0.0, 0.0)
    seen = rasterise_footprints(obstacle[None], (0, 0, 0), SPEC)
    past = np.stack([seen] * 3)
    predicted = np.zeros((4,) + SPEC.shape, np.float32)  # an over-smoothed prediction
    res = TemporalPlanner().plan(predicted, straight_path(), 0.5, state=10.0, past_grids=past)
    assert not any(overlap(b, obstacle) for b in ego_boxes(res.desired))
    # The static layer is what saved it: without it the planner drives straight into the box.
    from observenet.planning.temporal import TemporalConfig

    blind = TemporalPlanner(TemporalConfig(static_memory=False)).plan(
        predicted, straight_path(), 0.5, state=10.0, past_grids=past)
    assert np.abs(blind.desired.states[:, 1]).max() < 0.1


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_predicted_states_decide_which_side_to_pass(side):
    obstacle = box(20.0, 0.0, 0.0)
    seen = rasterise_footprints(obstacle[None], (0, 0, 0), SPEC)
    predicted = np.stack([seen] * 10).astype(np.float32)
    k = np.arange(1, 11)
    zhat = np.column_stack([5.0 * k, side * np.minimum(3.5, 3.5 * k / 3), np.full(10, 10.0), np.zeros(10)])
    # No kerbs: on the default road a 3.5 m pass on the right would leave the paved road.
    res = TemporalPlanner(dwa=DWAPlanner(NO_ROAD)).plan(predicted, straight_path(), 0.5, state=10.0, delta_rad=0.0,
                                                        past_grids=np.stack([seen, seen]), predicted_states=zhat)
    assert not any(overlap(b, obstacle) for b in ego_boxes(res.desired))
    assert (side * res.frames[:, 1]).max() > 2.0
    assert np.all(side * res.frames[:, 1] > -0.1)  # never on the other side


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_previous_plan_holds_the_side_a_swerve_began_on(side):
    """consistency_weight_per_m: with a car ahead and no predicted states, both sides are equally
    good; the previous tick's plan (passing on ``side``) decides, and without the weight the
    plan does not depend on it."""
    from observenet.planning.temporal import TemporalConfig

    obstacle = box(20.0, 0.0, 0.0)
    seen = rasterise_footprints(obstacle[None], (0, 0, 0), SPEC)
    predicted = np.stack([seen] * 10).astype(np.float32)
    k = np.arange(1, 11)
    previous = np.column_stack([5.0 * k, side * np.minimum(3.5, 3.5 * k / 3)])
    plans = {}
    for w in (0.0, 2.0):
        planner = TemporalPlanner(TemporalConfig(consistency_weight_per_m=w), dwa=DWAPlanner(NO_ROAD))
        plans[w] = [planner.plan(predicted, straight_path(), 0.5, state=10.0, delta_rad=0.0,
                                 past_grids=np.stack([seen, seen]), previous_xy=prev)
                    for prev in (previous, previous * [1, -1])]
    a, b = plans[2.0]
    assert not any(overlap(box_, obstacle) for box_ in ego_boxes(a.desired))
    assert (side * a.frames[:, 1]).max() > 2.0 and np.all(side * a.frames[:, 1] > -0.1)
    assert (-side * b.frames[:, 1]).max() > 2.0  # the mirrored previous plan: the other side
    np.testing.assert_array_equal(plans[0.0][0].frames, plans[0.0][1].frames)
    with pytest.raises(ValueError, match="previous_xy must be"):
        TemporalPlanner(TemporalConfig(consistency_weight_per_m=1.0)).plan(
            predicted, straight_path(), 0.5, state=10.0, past_grids=np.stack([seen, seen]), previous_xy=previous[:3])
    with pytest.raises(ValueError, match="consistency_weight_per_m"):
        TemporalConfig(consistency_weight_per_m=-1.0)


def test_a_world_plan_is_read_back_in_the_ego_frame_of_a_later_tick():
    """The driver keeps each tick's z_d in the world and reads it at the next tick's frame times
    in that tick's ego frame: straight on at 10 m/s from (0, 0) heading +y, read 0.1 s later
    from (0, 1) heading +y, is 5 m ahead at +0.5 s; NaN past the plan's end."""
    from observenet.drivers import _WorldPlan

    t = np.arange(0.0, 5.01, 0.1)
    plan = Trajectory(t_s=t, states=np.column_stack([10.0 * t, np.zeros_like(t), np.full_like(t, 10.0),
                                                     np.zeros_like(t)]))
    world = _WorldPlan.of(plan, 2.0, (0.0, 0.0, math.pi / 2))
    got = world.at(np.array([2.1 + 0.5, 2.1 + 4.9, 2.1 + 5.0]), (0.0, 1.0, math.pi / 2))
    np.testing.assert_allclose(got[:2], [[5.0, 0.0], [49.0, 0.0]], atol=1e-9)
    assert np.isnan(got[2]).all()


def test_reachable_keeps_a_moving_car_and_the_border_and_nothing_else():
    from observenet.planning.reach import reachable

    oldest = rasterise_footprints(box(30.0, 2.0, math.pi)[None], (0, 0, 0), SPEC) == 0  # free masks
    newest = rasterise_footprints(box(26.0, 2.0, math.pi)[None], (0, 0, 0), SPEC) == 0  # 2 m/s over 2 s
    times = 0.5 * np.arange(1, 11)
    reach = reachable(oldest, newest, times, 10.0, 2.0, SPEC)
    assert reach.shape == (10,) + SPEC.shape
    for k, t in enumerate(times):  # the car's future cells, coming at the ego at 10 m/s
        cells = rasterise_footprints(box(26.0 - 10.0 * t, 2.0, math.pi)[None], (0, 0, 0), SPEC).astype(bool)
        assert reach[k][cells].all()
    r, c = SPEC.xy_to_cell(np.array([[-30.0, -20.0]]))  # 32 m from the car, 21 m from the border
    assert not reach[:3, r[0], c[0]].any() and reach[-1, r[0], c[0]]  # out of reach for 1.5 s
    assert reach[:, 0, :].all() and reach[:, :, -1].all()  # something may drive in from outside
    # A static wall (in both frames) is not a source: only the border is.
    wall = np.ones(SPEC.shape, bool)
    wall[SPEC.xy_to_cell(np.stack([np.arange(-20.0, 20.0, 0.4), np.full(100, -4.0)], 1))] = False
    r, c = SPEC.xy_to_cell(np.array([[0.0, -2.0]]))
    assert not reachable(wall, wall, times, 10.0, 2.0, SPEC)[:9, r[0], c[0]].any()  # 51 m from the border


def test_reach_gate_lets_a_stopped_ego_drive_through_a_phantom_car():
    from observenet.planning.temporal import TemporalConfig

    # Nothing observed but a roadside wall; the network draws a car 8 m ahead in each of its
    # four frames (2 s), nearer the ego than anything observed moving or the border can get.
    wall = np.zeros(SPEC.shape, np.uint8)
    wall[SPEC.xy_to_cell(np.stack([np.arange(-40.0, 40.0, 0.4), np.full(200, -5.0)], 1))] = 1
    phantom = np.maximum(rasterise_footprints(box(8.0, 0.0, 0.0)[None], (0, 0, 0), SPEC), wall)
    pred = np.stack([phantom] * 4).astype(np.float32)
    past = np.stack([wall] * 5)
    gated = TemporalPlanner().plan(pred, straight_path(), 0.5, state=0.0, delta_rad=0.0, past_grids=past)
    raw = TemporalPlanner(TemporalConfig(reach_speed_mps=None)).plan(pred, straight_path(), 0.5, state=0.0,
                                                                     delta_rad=0.0, past_grids=past)
    assert raw.frames[-1, 0] < 1.0  # stands behind the phantom
    assert gated.frames[-1, 0] > 3.0 and gated.n_fallback == 0
    # A car really seen moving (it came 3 m closer over the memory) is kept in its frames.
    moved = rasterise_footprints(box(11.0, 0.0, 0.0)[None], (0, 0, 0), SPEC)
    seen = np.stack([np.maximum(moved, wall)] + [wall] * 3 + [phantom])
    kept = TemporalPlanner().plan(pred, straight_path(), 0.5, state=0.0, delta_rad=0.0, past_grids=seen)
    assert kept.frames[-1, 0] < 1.0


def test_temporal_planner_without_predictions_is_plain_dwa():
    obstacle = box(20.0, 0.0, 0.0)
    grid = rasterise_footprints(obstacle[None], (0, 0, 0), SPEC)
    dwa = DWAPlanner()
    res = TemporalPlanner(dwa=dwa).plan(None, straight_path(), 0.5, state=10.0, past_grids=grid[None])
    plain = dwa.plan(10.0, grid, straight_path())
    assert np.allclose(res.frames[0], plain.trajectory.sample([0.5]).states[0])


def test_temporal_planner_reuses_the_field_of_an_unchanged_frame(monkeypatch):
    import observenet.planning.temporal as temporal

    calls = []
    real = temporal.free_distance_field
    monkeypatch.setattr(temporal, "free_distance_field", lambda free, spec: calls.append(1) or real(free, spec))
    grid = rasterise_footprints(box(20.0, 6.0, 0.0)[None], (0, 0, 0), SPEC).astype(np.float32)
    moved = rasterise_footprints(box(20.0, -6.0, 0.0)[None], (0, 0, 0), SPEC).astype(np.float32)
    pred = np.stack([grid] * 4 + [moved] * 6)
    res = TemporalPlanner().plan(pred, straight_path(), 0.5, state=10.0, past_grids=grid[None])
    assert len(calls) == 2  # the observed frame (= the first 4 predictions) and the moved box
    assert res.frames.shape == (10, 4) and res.n_fallback == 0


def test_steering_estimate_from_past_states():
    radius = LIM.wheelbase_m / math.tan(0.2)
    ang = np.array([0.0, 0.4]) / radius * 10
    states = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), np.full(2, 8.0), ang], -1)
    assert steering_from_states(states, LIM.wheelbase_m, LIM.max_steer_rad) == pytest.approx(0.2, abs=1e-3)


# -- EKF ----------------------------------------------------------------------------------------
def test_ekf_reduces_the_error_of_noisy_states_on_a_circle():
    dt, k, delta, v = 0.5, 10, 0.15, 8.0
    z0 = np.array([0.0, 0.0, v, 0.0])
    truth = rollout(z0, np.zeros(k * 10), np.full(k * 10, delta), dt / 10, LIM.wheelbase_m)[10::10]
    rng = np.random.default_rng(7)
    ekf = AckermannEKF()
    raw, smoothed, raw_phi, smoothed_phi = [], [], [], []
    for _ in range(30):
        meas = truth + rng.normal(size=truth.shape) * [0.5, 0.5, 0.5, 0.05]
        out = ekf.smooth(meas, dt, z0)
        assert out.shape == (k, 4)
        raw.append(np.sum((meas - truth)[:, :2] ** 2, axis=1))
        smoothed.append(np.sum((out - truth)[:, :2] ** 2, axis=1))
        raw_phi.append((meas - truth)[:, 3] ** 2)
        smoothed_phi.append((out - truth)[:, 3] ** 2)
    assert math.sqrt(np.mean(smoothed)) < 0.6 * math.sqrt(np.mean(raw))
    assert math.sqrt(np.mean(smoothed_phi)) < 0.8 * math.sqrt(np.mean(raw_phi))
    # Noise-free measurements of a model trajectory stay put.
    assert np.abs(ekf.smooth(truth, dt, z0, initial_delta_rad=delta) - truth).max() < 0.05
    # The no_kalman ablation: bypassed.
    meas = truth + 0.3
    assert np.array_equal(AckermannEKF(EKFConfig(enabled=False)).smooth(meas, dt, z0), meas)


# -- TOPP-RA profiles ---------------------------------------------------------------------------
def bend(n: int = 50, radius_m: float = 15.0) -> np.ndarray:
    """A straight 15 m, then a left arc of the given radius; n points over 40 m."""
    s = np.linspace(0.0, 40.0, n)
    arc = np.stack([15 + radius_m * np.sin((s - 15) / radius_m), radius_m * (1 - np.cos((s - 15) / radius_m))], -1)
    return np.where(s[:, None] < 15, np.stack([s, np.zeros_like(s)], -1), arc)


def check_profile(pr, v_max: float, a_lat: float, tol: float = 1e-3) -> None:
    assert pr.v_mps.max() <= v_max * (1 + tol)
    assert np.all(pr.v_mps ** 2 * np.abs(pr.kappa_1pm) <= a_lat * (1 + tol))
    a = (pr.v_mps[1:] ** 2 - pr.v_mps[:-1] ** 2) / (2 * np.diff(pr.s_m))
    assert a.max() <= LIM.max_accel_mps2 * (1 + tol) and a.min() >= -LIM.max_decel_mps2 * (1 + tol)
    assert np.all(np.diff(pr.t_s) > 0)


@pytest.mark.parametrize("v0", [0.0, 5.0, 9.0, 12.0])
def test_profile_respects_speed_lateral_and_longitudinal_limits(v0):
    cfg = ProfileConfig(max_speed_mps=12.0, max_lat_accel_mps2=4.0)
    pr = SpeedProfiler(cfg).profile(bend(), v0)
    assert pr.feasible and not pr.fallback
    check_profile(pr, 12.0, 4.0)
    assert pr.v_mps[0] == pytest.approx(v0)
    # Time-optimal: the arc is driven at its lateral bound sqrt(4 * 15) = 7.75 m/s...
    assert pr.v_mps[-1] == pytest.approx(math.sqrt(4.0 * 15.0), rel=1e-2)
    # ... and the end speed is free (the plan continues beyond its end).
    assert pr.v_mps[-1] > 1.0
    traj = pr.to_trajectory()
    assert np.allclose(traj.xy, pr.xy) and len(traj) == len(pr.t_s)


def test_profile_honours_a_speed_cap_and_accelerates_at_the_limit():
    xy = np.stack([np.linspace(0, 40, 50), np.zeros(50)], -1)
    pr = SpeedProfiler().profile(xy, 0.0)
    # From rest at 3 m/s^2: v^2 = 2 a s until v_max (20 m/s needs 66 m: not reached).
    assert np.allclose(pr.v_mps, np.sqrt(2 * 3.0 * pr.s_m), rtol=2e-2, atol=0.2)
    cap = np.full(50, 6.0)
    capped = SpeedProfiler().profile(xy, 0.0, v_cap_mps=cap)
    assert capped.feasible and capped.v_mps.max() <= 6.0 * (1 + 1e-3)


def test_profile_follows_a_plan_that_starts_from_a_crawl():
    # A plan speeding up from 0.1 m/s at 1 m/s^2, sampled every 0.1 s, its speeds the cap: the
    # first samples lie centimetres apart, inside the first grid spacing. The profile must
    # speed up with the plan (it held 0.1 m/s for seconds, and a stopped car never restarted).
    t = np.arange(0.0, 5.01, 0.1)
    v = 0.1 + 1.0 * t
    xy = np.stack([0.1 * t + 0.5 * t ** 2, np.zeros_like(t)], -1)
    pr = SpeedProfiler().profile(xy, 0.1, v_cap_mps=v)
    assert pr.feasible
    np.testing.assert_allclose(pr.to_trajectory().sample([0.5, 1.0, 2.0, 4.0]).v_mps, [0.6, 1.1, 2.1, 4.1], atol=0.05)
    assert np.all(pr.v_mps <= np.interp(pr.s_m, xy[:, 0], v) + 1e-3)  # and not beyond the plan


def test_profile_falls_back_when_the_bend_comes_too_fast():
    pr = SpeedProfiler().profile(bend(), 20.0)  # 20 m/s cannot brake to 7.75 m/s in 15 m
    assert not pr.feasible and pr.fallback
    assert pr.v_mps[0] == pytest.approx(20.0)
    assert np.all(np.diff(pr.v_mps) <= 1e-9)  # braking, then the safe speed held
    assert pr.v_mps[-1] == pytest.approx(math.sqrt(4.0 * 15.0), rel=2e-2)
    a = (pr.v_mps[1:] ** 2 - pr.v_mps[:-1] ** 2) / (2 * np.diff(pr.s_m))
    assert a.min() >= -LIM.max_decel_mps2 * (1 + 1e-6)


def test_profile_of_a_stopped_plan():
    pr = SpeedProfiler().profile(np.zeros((20, 2)), 0.0)
    assert pr.feasible and len(pr.t_s) == 1 and pr.v_mps[0] == 0.0


# -- robustness (hypothesis) --------------------------------------------------------------------
_PLANNER = DWAPlanner()
_TEMPORAL = TemporalPlanner(dwa=_PLANNER)


def random_grid(seed: int, density: float, soft: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if soft:
        return rng.random(SPEC.shape).astype(np.float32) * (rng.random(SPEC.shape) < 4 * density)
    return (rng.random(SPEC.shape) < density).astype(np.uint8)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.floats(0.0, 0.3), soft=st.booleans(),
       v0=st.floats(0.0, 20.0), delta0=st.floats(-0.5, 0.5), offset=st.floats(-20.0, 20.0),
       heading=st.floats(-math.pi, math.pi), target=st.floats(0.0, 25.0))
def test_dwa_never_crashes_and_commands_stay_in_limits(seed, density, soft, v0, delta0, offset, heading, target):
    grid = random_grid(seed, density, soft)
    s = np.arange(-20.0, 60.0, 0.5)
    path = np.stack([s * math.cos(heading), offset + s * math.sin(heading)], -1)
    res = _PLANNER.plan(v0, grid, path, delta_rad=delta0, target_speed_mps=target)
    assert LIM.min_speed_mps <= res.v_target_mps <= LIM.max_speed_mps
    assert abs(res.delta_target_rad) <= LIM.max_steer_rad
    assert np.all(np.isfinite(res.trajectory.states))
    check_dynamics(res.trajectory)
    assert res.n_feasible == int(res.feasible.sum())
    assert res.fallback == (res.n_feasible == 0)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.floats(0.0, 0.2), v0=st.floats(0.0, 20.0),
       delta0=st.floats(-0.5, 0.5), k=st.integers(0, 4))
def test_temporal_planner_never_crashes_and_stays_in_limits(seed, density, v0, delta0, k):
    past = np.stack([random_grid(seed + i, density, False) for i in range(2)])
    pred = np.stack([random_grid(seed + 10 + i, density, True) for i in range(k)]) if k else None
    zhat = np.column_stack([np.arange(1, k + 1) * 5.0, np.zeros((k, 3))]) if k else None
    res = _TEMPORAL.plan(pred, straight_path(), 0.5, state=v0, delta_rad=delta0, past_grids=past,
                         predicted_states=zhat)
    assert res.frames.shape == (max(k, 1), 4)
    assert np.all(np.isfinite(res.desired.states))
    assert np.all((res.frames[:, 2] >= -1e-9) & (res.frames[:, 2] <= max(v0, LIM.max_speed_mps) + 1e-9))
    check_dynamics(res.desired)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.floats(0.0, 0.2), n_starts=st.integers(1, 5),
       check=st.sampled_from([None, 1.5]), fallback=st.sampled_from(["brake", "latest"]),
       kerbs=st.booleans())
def test_a_batch_of_starts_plans_exactly_as_one_call_per_start(seed, density, n_starts, check, fallback, kerbs):
    # Starts spread over the road (some on the shoulder, near a kerb: the kerb moves out for
    # them), speeds and steering of every kind, two paths (the temporal planner's shifted
    # ones), and a grid, prior and time of a chained step: every array of every result is equal.
    rng = np.random.default_rng(seed)
    fields = np.stack([_PLANNER.distance_field(random_grid(seed + i, density, True)) for i in range(3)])
    ts = np.array([0.0, 0.5, 1.0])
    paths = [ReferencePath(straight_path(), 2.0), ReferencePath(straight_path(), 2.0).offset(3.5)]
    starts = np.column_stack([rng.uniform(-2, 10, n_starts), rng.uniform(-5, 8, n_starts),
                              rng.uniform(0, 15, n_starts), rng.uniform(-0.6, 0.6, n_starts)])
    deltas = rng.uniform(-0.5, 0.5, n_starts)
    on = [paths[i] for i in rng.integers(0, 2, n_starts)]
    prior = StatePrior(np.array([0.5, 1.0, 1.5]), np.array([[5.0, 0.0], [10.0, 0.5], [15.0, 1.0]]), 0.5)
    kw = dict(t0_s=0.5, target_speed_mps=9.0, prior=prior, fallback=fallback, check_time_s=check)
    lefts = rng.uniform(0.5, 8.0, n_starts) if kerbs else [None] * n_starts  # some beyond road_left_m
    batch = _PLANNER.plan_batch(starts, fields, ts, on, delta_rad=deltas, **kw,
                                left_kerb_m=lefts if kerbs else None)
    for start, delta, path, left, got in zip(starts, deltas, on, lefts, batch):
        want = _PLANNER.plan_in_time(start, fields, ts, path, delta_rad=delta, **kw, left_kerb_m=left)
        assert got.fallback == want.fallback and got.best_index == want.best_index
        for name in ("samples", "candidates", "candidate_delta", "costs", "feasible", "clearance_m"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert all(np.array_equal(got.cost_terms[k], want.cost_terms[k]) for k in want.cost_terms)
        assert np.array_equal(got.trajectory.states, want.trajectory.states)


def test_arc_lengths_are_the_projections_arc_lengths():
    rng = np.random.default_rng(3)
    line = ReferencePath(np.cumsum(rng.normal(size=(30, 2)) * 4.0, axis=0), 2.0)
    pts = rng.normal(size=(50, 2)) * 30.0
    assert np.array_equal(line.arc_lengths(pts), [line.project(p).s_m for p in pts])
    grouped = line.distance_grouped(pts.reshape(10, 5, 2), [4, 6], [0.0, 30.0], [40.0, 90.0], signed=True)
    assert np.array_equal(grouped[:4], line.distance(pts[:20].reshape(4, 5, 2), 0.0, 40.0, signed=True))
    assert np.array_equal(grouped[4:], line.distance(pts[20:].reshape(6, 5, 2), 30.0, 90.0, signed=True))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n=st.integers(2, 60), v0=st.floats(0.0, 20.0),
       spacing=st.floats(0.0, 2.0), kappa_max=st.floats(0.0, 0.3))
def test_profile_never_crashes_and_respects_limits_when_feasible(seed, n, v0, spacing, kappa_max):
    # A drivable path: random piecewise-constant curvature; spacing 0 is a stopped plan.
    rng = np.random.default_rng(seed)
    kappa = np.repeat(rng.uniform(-kappa_max, kappa_max, n // 5 + 1), 5)[:n - 1]
    phi = np.concatenate([[0.0], np.cumsum(kappa * spacing)])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(spacing * np.stack([np.cos(phi[:-1]), np.sin(phi[:-1])], -1), axis=0)])
    pr = SpeedProfiler().profile(xy, v0)
    assert np.all(np.isfinite(pr.v_mps)) and np.all(np.isfinite(pr.t_s))
    assert pr.feasible != pr.fallback
    assert pr.v_mps[0] == pytest.approx(v0) or len(pr.t_s) == 1
    if pr.feasible and len(pr.t_s) > 1:
        check_profile(pr, LIM.max_speed_mps, ProfileConfig().max_lat_accel_mps2)
    elif pr.fallback:  # the stated conservative profile: monotone ramp at the limits
        a = (pr.v_mps[1:] ** 2 - pr.v_mps[:-1] ** 2) / (2 * np.diff(pr.s_m))
        assert a.max() <= LIM.max_accel_mps2 * (1 + 1e-6) and a.min() >= -LIM.max_decel_mps2 * (1 + 1e-6)


# -- dead ends: the latest-contact fallback, chained steps that change lanes ----------------------
def corridor(y_low_m: float, y_high_m: float) -> list[np.ndarray]:
    """Two 1 m thick walls along x: below ``y_low_m`` and above ``y_high_m``."""
    return [np.array([[-20.0, y0], [80.0, y0], [80.0, y0 + d], [-20.0, y0 + d]])
            for y0, d in ((y_low_m, -1.0), (y_high_m, 1.0))]


def test_latest_fallback_meets_a_head_on_car_no_sooner_and_no_faster_than_braking():
    dwa = DWAPlanner()
    walls = corridor(-2.6, 2.6)  # one lane, no way around the oncoming car
    ts = np.arange(0.0, 3.01, 0.5)
    fields = np.stack([dwa.distance_field(rasterise_footprints(
        np.stack([box(20.0 - 10.0 * t, 0.0, math.pi)] + walls), (0, 0, 0), SPEC)) for t in ts])
    out = {}
    for mode in ("brake", "latest"):
        res = dwa.plan_in_time(12.0, fields, ts, straight_path(), delta_rad=0.05, fallback=mode)
        assert res.fallback and res.n_feasible == 0
        clear = dwa._clearance(res.trajectory.states[None], fields, ts, 0.0)[0]
        hit = int(np.argmax(clear < dwa.config.collision_margin_m))
        out[mode] = (hit, res.trajectory.states[hit + 1, 2], res)
    assert out["latest"][0] >= out["brake"][0]
    assert out["latest"][1] <= out["brake"][1] + 1e-9  # not a faster impact than the stop
    assert out["latest"][2].best_index >= 0 and out["brake"][2].best_index == -1
    with pytest.raises(ValueError, match="fallback"):
        dwa.plan_in_time(12.0, fields, ts, straight_path(), fallback="swerve")


def test_chained_steps_change_lanes_where_single_arcs_cannot():
    from observenet.planning.temporal import TemporalConfig

    # A stopped car in the ego's lane of a two-lane road with walls 0.7 m beyond the lanes: a
    # constant-curvature arc that clears the car runs into the far wall within 3 s, so plain
    # DWA (and chained steps each checked over 3 s) can only stop behind it. Path weight 0.3:
    # passing is then worth more than waiting (with the default weights both planners wait).
    car = box(30.0, 0.0, 0.0)
    grid = rasterise_footprints(np.stack([car] + corridor(-2.6, 7.0)), (0, 0, 0), SPEC)
    pred = np.stack([grid] * 10).astype(np.float32)
    dwa = DWAPlanner(DWAConfig(path_weight_per_m=0.3, path_cost_cap_m=4.0))
    kw = dict(state=10.0, delta_rad=0.0, past_grids=np.stack([grid, grid]))
    old = TemporalPlanner(TemporalConfig(step_check_s=None, alternatives=0, fallback="brake"), dwa).plan(
        pred, straight_path(), 0.5, **kw)
    new = TemporalPlanner(TemporalConfig(), dwa).plan(pred, straight_path(), 0.5, **kw)
    assert old.frames[-1, 0] < 25.0  # stopped behind the car (its rear at 28 m)
    assert new.n_fallback == 0 and new.frames[-1, 0] > 32.0  # past the car's front ...
    assert new.desired.states[:, 1].max() > 3.0  # ... in the other lane
    walls = corridor(-2.6, 7.0)
    assert not any(overlap(b, o) for b in ego_boxes(new.desired) for o in [car] + walls)
    check_dynamics(new.desired)


def test_alternatives_cost_nothing_while_no_step_is_blocked():
    from observenet.planning.temporal import TemporalConfig

    grid = rasterise_footprints(box(20.0, 6.0, 0.0)[None], (0, 0, 0), SPEC).astype(np.float32)
    pred = np.stack([grid] * 10)
    greedy = TemporalPlanner(TemporalConfig(alternatives=0)).plan(pred, straight_path(), 0.5, state=10.0,
                                                                   past_grids=grid[None])
    res = TemporalPlanner().plan(pred, straight_path(), 0.5, state=10.0, past_grids=grid[None])
    assert res.alternatives_tried == 0 and res.n_fallback == greedy.n_fallback == 0
    assert np.array_equal(res.frames, greedy.frames)


def test_reference_path_offset_is_parallel_at_the_offset():
    straight = ReferencePath(straight_path(), 2.0)
    left = straight.offset(3.5)
    assert np.allclose(left.points[:, 1], 3.5) and np.allclose(left.points[:, 0], straight.points[:, 0])
    assert straight.offset(0.0) is straight
    theta = np.linspace(0.0, math.pi, 200)  # counter-clockwise half circle of radius 30 m
    arc = ReferencePath(np.stack([30 * np.sin(theta), 30 - 30 * np.cos(theta)], 1), 1.0)
    inner, outer = arc.offset(2.0), arc.offset(-2.0)  # left of a left turn is its inside
    assert np.allclose(np.hypot(inner.points[:, 0], inner.points[:, 1] - 30), 28.0, atol=0.01)
    assert np.allclose(np.hypot(outer.points[:, 0], outer.points[:, 1] - 30), 32.0, atol=0.01)


def test_offset_alternatives_swerve_around_an_oncoming_car_in_the_ego_lane():
    from observenet.planning.temporal import TemporalConfig

    # A car comes head-on in the ego's lane at 10 m/s on a two-lane road; the other lane is free.
    # Every greedy step prefers the ego lane and the blockage shows only steps later: without
    # the shifted paths the chain ends blocked (the meeting is unavoidable by braking alone).
    walls = corridor(-2.6, 7.0)
    frame_dt, k = 0.5, 10

    def oncoming(t):
        return box(60.0 - 10.0 * t, 0.0, math.pi)

    grids = [rasterise_footprints(np.stack([oncoming(frame_dt * i)] + walls), (0, 0, 0), SPEC)
             for i in range(k + 1)]
    kw = dict(state=10.0, delta_rad=0.0, past_grids=np.stack(grids[:1] * 2))
    pred = np.stack(grids[1:]).astype(np.float32)
    lane_bound = TemporalPlanner(TemporalConfig(offset_alternatives_m=())).plan(pred, straight_path(), frame_dt, **kw)
    res = TemporalPlanner().plan(pred, straight_path(), frame_dt, **kw)
    assert lane_bound.n_fallback > 0 and lane_bound.path_offset_m == 0.0
    assert res.n_fallback == 0 and res.path_offset_m == 3.5
    dense = res.desired.sample(np.arange(0.0, res.desired.t_s[-1], 0.05))
    assert not any(overlap(box(x, y, phi), o) for t, (x, y, _, phi) in zip(dense.t_s, dense.states)
                   for o in [oncoming(t)] + walls)
    assert res.frames[:, 1].max() > 2.5  # in the other lane when they meet
    check_dynamics(res.desired)
    # The shifted paths are tried only because stopping would not avoid the car; behind a
    # stopped car braking is clear, and a blocked chain there keeps to its lane.
    from observenet.planning.dwa import free_distance_field

    planner, times = TemporalPlanner(), np.arange(k + 1) * frame_dt
    head_on = np.stack([free_distance_field(g == 0, SPEC) for g in grids])
    parked = np.stack([free_distance_field(rasterise_footprints(np.stack([box(30.0, 0.0, 0.0)] + walls),
                                                                (0, 0, 0), SPEC) == 0, SPEC)] * (k + 1))
    start = planner.dwa._start(10.0)
    assert not planner._stop_is_clear(start, 0.0, head_on, times, k * frame_dt)
    assert planner._stop_is_clear(start, 0.0, parked, times, k * frame_dt)
    with pytest.raises(ValueError, match="offset_alternatives_m"):
        TemporalConfig(offset_alternatives_m=(0.0,))


def test_offset_alternatives_pass_a_stopped_car_instead_of_waiting_behind_it():
    from observenet.planning.temporal import TemporalConfig

    # The stopped car of the lane-change test, default weights: stopping behind it is feasible,
    # so only the progress rule (here: less than 70 % of the target speed's way; off by
    # default) tries the other lane.
    car = box(30.0, 0.0, 0.0)
    walls = corridor(-2.6, 7.0)
    grid = rasterise_footprints(np.stack([car] + walls), (0, 0, 0), SPEC)
    pred = np.stack([grid] * 10).astype(np.float32)
    kw = dict(state=10.0, delta_rad=0.0, past_grids=np.stack([grid, grid]))
    waits = TemporalPlanner().plan(pred, straight_path(), 0.5, **kw)
    res = TemporalPlanner(TemporalConfig(offset_slow_fraction=0.7)).plan(pred, straight_path(), 0.5, **kw)
    assert waits.n_fallback == 0 and waits.frames[-1, 0] < 25.0 and waits.path_offset_m == 0.0
    assert res.n_fallback == 0 and res.path_offset_m == 3.5
    assert res.frames[-1, 0] > 32.0 and res.desired.states[:, 1].max() > 3.0  # past it, in the other lane
    assert not any(overlap(b, o) for b in ego_boxes(res.desired) for o in [car] + walls)
    check_dynamics(res.desired)


def test_the_wide_gap_settings_are_checked():
    from observenet.planning.temporal import TemporalConfig

    for name in ("gap_clearance_m", "gap_gain_m"):
        with pytest.raises(ValueError, match=f"TemporalConfig.{name} must be >= 0 m"):
            TemporalConfig(**{name: -0.5})
    assert TemporalConfig().gap_clearance_m == 0.0  # off by default
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="TemporalConfig.warmup_left_kerb_m must be null or > 0 m"):
            TemporalConfig(warmup_left_kerb_m=bad)
    assert TemporalConfig().warmup_left_kerb_m is None  # off by default
