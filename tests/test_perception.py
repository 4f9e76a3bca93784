"""Perception: filters (eqs. 3-5), GridSpec, rasterisation, voxel vs OctoMap backends, warping."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from observenet.perception import (EGO_ROOF_HEIGHT_M, GridSpec, Perception, PerceptionConfig,
                                   ego_to_world, filter_points, rasterise_footprints,
                                   rasterise_points, rasterise_route, sensor_to_ego, warp_grid,
                                   warp_grids, world_to_ego)
from observenet.perception.voxel import occupied_voxel_centres, pack_keys, unpack_keys
from observenet.perception.warp import warp_matrix

SPEC = GridSpec()
CFG = PerceptionConfig()
RES = SPEC.resolution_m


def polar(r_m: float, az_deg: float, z_m: float = 1.0) -> list[float]:
    a = math.radians(az_deg)
    return [r_m * math.cos(a), r_m * math.sin(a), z_m]


def one_cell(row: int, col: int, spec: GridSpec = SPEC) -> np.ndarray:
    g = np.zeros(spec.shape, np.uint8)
    g[row, col] = 1
    return g


# -- filters ---------------------------------------------------------------------------------
def test_distance_filter_is_strict_and_3d():
    pts = np.array([[49.9, 0.0, 1.0],     # kept
                    [50.0, 0.0, 1.0],     # d == T_d: dropped (eq. 3 is strict)
                    [30.0, -39.9, 1.0],   # d = 49.92: kept
                    [-49.99, 0.0, 1.0],   # planar 49.99, 3D 50.00001: dropped
                    [-49.9, 0.0, 1.0]])   # behind, kept
    np.testing.assert_array_equal(filter_points(pts, CFG), [True, False, True, False, True])
    near = PerceptionConfig(max_distance_m=10.0)
    np.testing.assert_array_equal(filter_points(np.array([[9.9, 0, 1.0], [10.0, 0, 0.5]]), near),
                                  [True, False])


def test_height_filter_removes_the_road_and_points_above_the_roof():
    z = np.array([0.0, -0.1, 0.24, 0.25, 1.0, EGO_ROOF_HEIGHT_M, EGO_ROOF_HEIGHT_M + 0.01, 5.0])
    pts = np.c_[np.full_like(z, 10.0), np.zeros_like(z), z]
    np.testing.assert_array_equal(filter_points(pts, CFG),
                                  [False, False, False, True, True, True, False, False])


def test_default_max_height_is_the_ego_roof_height():
    from sim_pybullet.vehicle import VehicleParams
    assert CFG.max_height_m == pytest.approx(VehicleParams().height_m)
    assert CFG.min_height_m == 0.25 and CFG.max_distance_m == 50.0 and CFG.fov_half_deg == 80.0


@pytest.mark.parametrize("az_deg, kept", [
    (0, True), (45, True), (79.5, True), (80.5, False), (90, False), (99.5, False),
    (100.5, True), (135, True), (180, True), (-45, True), (-79.5, True), (-85, False),
    (-90, False), (-99.5, False), (-100.5, True), (-180, True)])
def test_fov_filter_drops_the_side_wedges(az_deg, kept):
    assert filter_points(np.array([polar(20.0, az_deg)]), CFG)[0] == kept


def test_fov_half_angle_is_configurable():
    pts = np.array([polar(20.0, a) for a in (30, 50, 130, 150)])
    np.testing.assert_array_equal(filter_points(pts, PerceptionConfig(fov_half_deg=40)),
                                  [True, False, False, True])
    assert filter_points(np.array([polar(20.0, 90)]), PerceptionConfig(fov_half_deg=90))[0]


def test_filters_combine_and_reject_non_finite():
    pts = np.array([polar(20, 0, 1.0), polar(20, 90, 1.0), polar(20, 0, 0.0), polar(60, 0, 1.0),
                    [np.nan, 0, 1], [np.inf, 0, 1], [10, 0, np.nan]])
    np.testing.assert_array_equal(filter_points(pts, CFG), [True, False, False, False, False, False, False])
    assert filter_points(np.zeros((0, 3)), CFG).shape == (0,)


@pytest.mark.parametrize("kwargs, field", [
    (dict(max_distance_m=0.0), "max_distance_m"), (dict(max_distance_m=float("nan")), "max_distance_m"),
    (dict(min_height_m=2.0), "max_height_m"), (dict(fov_half_deg=0.0), "fov_half_deg"),
    (dict(fov_half_deg=95.0), "fov_half_deg"), (dict(backend="gpu"), "backend"),
    (dict(voxel_m=0.0), "voxel_m"), (dict(voxel_m=-1.0), "voxel_m")])
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PerceptionConfig(**kwargs)


def test_sensor_to_ego_shifts_by_the_mount():
    pts = np.array([[1.0, 2.0, -1.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(sensor_to_ego(pts, np.array([1.3, 0.0, 1.77])),
                               [[2.3, 2.0, 0.77], [1.3, 0.0, 1.77]])
    with pytest.raises(ValueError):
        sensor_to_ego(np.zeros((3, 2)), np.zeros(3))


# -- GridSpec ----------------------------------------------------------------------------------
def test_default_grid_geometry():
    assert SPEC.cells == 128 and SPEC.shape == (128, 128)
    assert SPEC.x_max_m == pytest.approx(51.2) and SPEC.y_max_m == pytest.approx(51.2)
    rows, cols = SPEC.xy_to_cell(np.array([[50.0, 0.0]]))
    assert SPEC.inside(rows, cols).all() and rows[0] == 1
    # Half-open cells: x = x_max - r * res is in row r - 1; the ego origin is in cell (63, 63).
    rows, cols = SPEC.xy_to_cell(np.array([[0.0, 0.0], [51.2, 0.0], [-51.2, -51.2], [0.8, -0.8]]))
    np.testing.assert_array_equal(rows, [63, -1, 127, 62])
    np.testing.assert_array_equal(cols, [63, 63, 127, 64])
    np.testing.assert_array_equal(SPEC.inside(rows, cols), [True, False, True, True])


def test_grid_round_trips():
    r, c = np.meshgrid(np.arange(128), np.arange(128), indexing="ij")
    xy = SPEC.cell_to_xy(r.ravel(), c.ravel())
    rows, cols = SPEC.xy_to_cell(xy)
    np.testing.assert_array_equal(rows, r.ravel())
    np.testing.assert_array_equal(cols, c.ravel())
    pts = np.random.default_rng(0).uniform(-51, 51, (1000, 2))
    back = SPEC.cell_to_xy(*SPEC.xy_to_cell(pts))
    assert np.abs(back - pts).max() <= RES / 2 + 1e-9
    np.testing.assert_allclose(SPEC.cell_to_xy([0], [0]), [[50.8, 50.8]])


def test_forward_offset_moves_the_grid_ahead():
    g = GridSpec(size_m=64.0, resolution_m=0.5, forward_offset_m=20.0)
    assert g.cells == 128 and g.x_max_m == 52.0 and g.y_max_m == 32.0
    rows, cols = g.xy_to_cell(np.array([[51.9, 0.0], [-11.9, 0.0], [-12.1, 0.0]]))
    np.testing.assert_array_equal(g.inside(rows, cols), [True, True, False])


@pytest.mark.parametrize("kwargs, field", [(dict(resolution_m=0.0), "resolution_m"),
                                           (dict(resolution_m=-0.8), "resolution_m"),
                                           (dict(size_m=100.1), "size_m"),
                                           (dict(size_m=0.0), "size_m"),
                                           (dict(forward_offset_m=float("inf")), "forward_offset_m")])
def test_gridspec_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        GridSpec(**kwargs)


# -- rasterisation ----------------------------------------------------------------------------
def test_rasterise_points_lands_in_known_cells():
    xy = np.array([[20.4, 0.4], [-0.4, -0.4], [51.0, 51.0], [-51.0, -51.0], [60.0, 0.0], [0.0, -60.0]])
    g = rasterise_points(xy, SPEC)
    assert g.dtype == np.uint8 and g.shape == (128, 128)
    assert set(zip(*np.nonzero(g))) == {(38, 63), (64, 64), (0, 0), (127, 127)}


def test_occupancy_of_hand_made_points():
    pts = np.array([[20.4, 0.4, 1.0], [20.6, 0.7, 0.6],  # one cell (38, 63), two hits
                    [-10.2, 3.4, 0.5],                   # behind: (76, 59)
                    [15.0, 0.0, 0.0],                    # road
                    [0.0, 10.0, 1.0],                    # left side wedge
                    [45.0, 0.0, 2.0]])                   # above the roof
    for backend in ("voxel", "octomap"):
        if backend == "octomap":
            pytest.importorskip("pyoctomap")
        g = Perception(SPEC, PerceptionConfig(backend=backend)).occupancy(pts)
        assert set(zip(*np.nonzero(g))) == {(38, 63), (76, 59)}, backend
    assert Perception().occupancy(np.zeros((0, 3))).sum() == 0


def test_rasterise_route_along_the_heading_is_the_ego_column():
    pose = (3.0, -2.0, 0.7)
    s = np.arange(-30.0, 80.0, 0.5)
    route = np.c_[pose[0] + s * math.cos(pose[2]), pose[1] + s * math.sin(pose[2])]
    g = rasterise_route(route, pose, SPEC)
    ego_row, ego_col = (int(v[0]) for v in SPEC.xy_to_cell(np.zeros((1, 2))))
    rows, cols = np.nonzero(g)
    assert set(cols) == {ego_col} == {63}
    np.testing.assert_array_equal(np.unique(rows), np.arange(0, 102))  # x from 51.2 down to -30
    assert g[ego_row, ego_col] == 1
    wide = rasterise_route(route, pose, SPEC, thickness_cells=3)
    assert set(np.nonzero(wide)[1]) == {62, 63, 64}
    with pytest.raises(ValueError, match="thickness_cells"):
        rasterise_route(route, pose, SPEC, thickness_cells=0)


def test_rasterise_route_turning_right_and_out_of_grid():
    pose = (0.0, 0.0, 0.0)
    route = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, -20.0]])  # ahead, then to the right
    g = rasterise_route(route, pose, SPEC)
    r20 = int(SPEC.xy_to_cell(np.array([[20.0, 0.0]]))[0][0])
    c20 = int(SPEC.xy_to_cell(np.array([[20.0, -20.0]]))[1][0])
    assert g[r20, 63] and g[r20, c20] and g[r20, 63:c20 + 1].all()
    assert g[:, :63].sum() == 0  # nothing to the left
    far = rasterise_route(np.array([[500.0, 500.0], [600.0, 500.0]]), pose, SPEC)
    assert far.sum() == 0


def test_rasterise_footprints_fills_the_vehicle_rectangle():
    # A 4 x 2 m axis-aligned rectangle in world coordinates, ego at (100, 50) facing +x.
    pose = (100.0, 50.0, 0.0)
    corners = np.array([[[112.0, 51.0], [108.0, 51.0], [108.0, 49.0], [112.0, 49.0]]])
    g = rasterise_footprints(corners, pose, SPEC)
    r, c = np.nonzero(g)
    xy = SPEC.cell_to_xy(r, c)
    assert xy[:, 0].min() >= 8.0 - RES and xy[:, 0].max() <= 12.0 + RES
    assert xy[:, 1].min() >= -1.0 - RES and xy[:, 1].max() <= 1.0 + RES
    assert 5 * 2 <= g.sum() <= 6 * 4  # 5 x 2.5 cells of area
    centre = SPEC.xy_to_cell(np.array([[10.0, 0.2]]))
    assert g[centre[0][0], centre[1][0]] == 1
    assert rasterise_footprints(np.zeros((0, 4, 2)), pose, SPEC).sum() == 0


# -- a real lidar sweep ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def sweep():
    from sim_pybullet import scenarios
    from sim_pybullet.lidar import Lidar

    with scenarios.build("multi_vehicle", 0) as sc:
        lidar = Lidar(sc.ego)
        scan = lidar.scan()
        ego = sc.ego.state()
        lead = sc.traffic[0].vehicle
        yield dict(points=sensor_to_ego(scan.points, lidar.mount_xyz), body_ids=scan.point_body_ids,
                   pose=(ego.x_m, ego.y_m, ego.phi_rad), lead_state=lead.state(), lead_id=lead.body_id,
                   params=lead.params, ground_id=sc.world.ground_id,
                   traffic_ids=[a.vehicle.body_id for a in sc.traffic])


def test_real_sweep_sees_the_other_car_and_a_free_road(sweep):
    per = Perception()
    occ, moving = per.occupancy_layers(sweep["points"], sweep["body_ids"], sweep["traffic_ids"])
    assert occ.shape == moving.shape == (128, 128) and occ.dtype == moving.dtype == np.uint8
    assert np.all(moving <= occ)
    s = sweep["lead_state"]
    corners = sweep["params"].footprint(s.x_m, s.y_m, s.phi_rad)
    box = rasterise_footprints(corners[None], sweep["pose"], SPEC)
    near_box = cv2.dilate(box, np.ones((3, 3), np.uint8))
    lead_cells = occ & near_box
    assert lead_cells.sum() >= 2  # the lead car's rear face, about 38 m ahead, is seen
    assert np.all(moving <= near_box)  # every moving cell lies on a vehicle (only the lead here)
    assert moving.sum() == lead_cells.sum()
    # The lane between the ego and the lead car is free although the raw sweep hits the road there.
    ego_xy = world_to_ego(corners, sweep["pose"])
    lane = (slice(int(SPEC.xy_to_cell(np.array([[ego_xy[:, 0].min() - 2, 0]]))[0][0]),
                  int(SPEC.xy_to_cell(np.array([[5.0, 0]]))[0][0])), slice(62, 66))
    assert occ[lane].sum() == 0
    pts, ids = sweep["points"], sweep["body_ids"]
    road = rasterise_points(pts[ids == sweep["ground_id"], :2], SPEC)
    assert road[lane].sum() > 10
    # Only kept hits are drawn: the ground never, other bodies only where they pass the filters.
    assert (occ & ~rasterise_points(pts[filter_points(pts, CFG), :2], SPEC).astype(bool)).sum() == 0


def test_voxel_and_octomap_backends_agree_on_a_real_sweep(sweep, tmp_path):
    pytest.importorskip("pyoctomap")
    from observenet.perception.octree import build_octree, occupied_leaf_centres

    pts = sweep["points"]
    vox = Perception(SPEC, PerceptionConfig(backend="voxel"))
    octo = Perception(SPEC, PerceptionConfig(backend="octomap"))
    g_v, g_o = vox.occupancy(pts), octo.occupancy(pts)
    assert g_v.sum() > 50
    np.testing.assert_array_equal(g_v, g_o)  # exactly: same voxel arithmetic, hits only
    with pytest.raises(ValueError, match="the voxel backend builds no tree"):
        vox.occupancy_with_octree(pts)
    g_t, tree = octo.occupancy_with_octree(pts)
    np.testing.assert_array_equal(g_t, g_o)
    kept = pts[filter_points(pts, CFG)]
    want = occupied_voxel_centres(kept, RES)
    got = occupied_leaf_centres(tree)
    np.testing.assert_allclose(np.unique(np.round(got / RES - 0.5).astype(int), axis=0),
                               np.round(want / RES - 0.5).astype(int))
    # Ray casting from the sensor adds free space but, within one sweep, hits win: same voxels.
    rays = occupied_leaf_centres(build_octree(kept, RES, sensor_origin=np.array([1.3, 0.0, 1.77])))
    assert len(rays) == len(want)
    np.testing.assert_allclose(np.sort(pack_keys(np.round(rays / RES - 0.5).astype(np.int64))),
                               pack_keys(np.round(want / RES - 0.5).astype(np.int64)))
    path = tmp_path / "sweep.bt"
    tree.writeBinary(str(path))
    assert path.stat().st_size > 100


def test_finer_voxels_and_layers_agree_between_backends(sweep):
    pytest.importorskip("pyoctomap")
    pts, ids = sweep["points"], sweep["body_ids"]
    out = [Perception(SPEC, PerceptionConfig(backend=b, voxel_m=0.3)).occupancy_layers(pts, ids, sweep["traffic_ids"])
           for b in ("voxel", "octomap")]
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])


def test_pack_keys_round_trip_and_range():
    k = np.array([[0, 0, 0], [-5, 7, -1], [(1 << 20) - 1, -(1 << 20), 3]])
    np.testing.assert_array_equal(unpack_keys(pack_keys(k)), k)
    with pytest.raises(ValueError):
        pack_keys(np.array([[1 << 20, 0, 0]]))
    with pytest.raises(ValueError, match="voxel_m"):
        Perception(SPEC, PerceptionConfig(voxel_m=1e-6))


clouds = arrays(np.float64, st.tuples(st.integers(0, 200), st.just(3)),
                elements=st.one_of(st.floats(-80, 80, allow_nan=False),
                                   st.sampled_from([0.0, 0.25, 0.8, 1.52, 20.0, -51.2, 51.2, np.nan, np.inf])))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clouds)
def test_random_clouds_give_binary_grids_and_backends_agree(points):
    per = Perception()
    g = per.occupancy(points)
    assert g.shape == (128, 128) and g.dtype == np.uint8
    assert set(np.unique(g)) <= {0, 1}
    kept = points[filter_points(points, CFG)]
    assert g.sum() <= len(kept)
    # Voxels of the grid's size, aligned with its cells: each occupied cell holds a kept point
    # (within one cell: the grid's boundary tolerance of 1e-9 cells is not the voxels').
    direct = rasterise_points(kept[:, :2], SPEC)
    grow = np.ones((3, 3), np.uint8)
    assert np.all(g <= cv2.dilate(direct, grow)) and np.all(direct <= cv2.dilate(g, grow))
    try:
        import pyoctomap  # noqa: F401
    except ImportError:
        return
    np.testing.assert_array_equal(Perception(SPEC, PerceptionConfig(backend="octomap")).occupancy(points), g)


# -- frames and warping -----------------------------------------------------------------------
def test_world_ego_round_trip_and_known_values():
    pose = (10.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(world_to_ego(np.array([[10.0, 5.0], [9.0, 0.0]]), pose), [[5.0, 0.0], [0.0, 1.0]],
                               atol=1e-12)
    xy = np.random.default_rng(1).normal(0, 30, (50, 2))
    for p in [(3.0, -4.0, 2.5), (0, 0, 0), (-100, 7, -3.0)]:
        np.testing.assert_allclose(ego_to_world(world_to_ego(xy, p), p), xy, atol=1e-9)
    with pytest.raises(ValueError):
        world_to_ego(xy, (0.0, 0.0))


def test_warp_identity_and_far_translation():
    g = (np.random.default_rng(2).uniform(size=SPEC.shape) < 0.1).astype(np.uint8)
    np.testing.assert_array_equal(warp_grid(g, (5, 5, 1.0), (5, 5, 1.0), SPEC), g)
    assert warp_grid(g, (0, 0, 0), (200.0, 0, 0), SPEC).sum() == 0  # everything came from outside


def test_warp_translation_8m_forward_moves_a_cell_10_cells_back():
    rows, cols = SPEC.xy_to_cell(np.array([[20.4, 0.4]]))
    g = one_cell(rows[0], cols[0])
    out = warp_grid(g, (0.0, 0.0, 0.0), (8.0, 0.0, 0.0), SPEC)
    assert list(zip(*np.nonzero(out))) == [(rows[0] + 10, cols[0])]
    assert SPEC.cell_to_xy([rows[0] + 10], [cols[0]])[0, 0] == pytest.approx(12.4)
    # The same along an arbitrary world heading.
    phi = 2.2
    start = (40.0, -7.0, phi)
    end = (40.0 + 8 * math.cos(phi), -7.0 + 8 * math.sin(phi), phi)
    assert list(zip(*np.nonzero(warp_grid(g, start, end, SPEC)))) == [(rows[0] + 10, cols[0])]
    # Moving 4 m to the left shifts things 5 cells to the right (larger column).
    out = warp_grid(g, (0.0, 0.0, 0.0), (0.0, 4.0, 0.0), SPEC)
    assert list(zip(*np.nonzero(out))) == [(rows[0], cols[0] + 5)]


def test_warp_rotation_by_90_deg_left_puts_what_was_ahead_on_the_right():
    rows, cols = SPEC.xy_to_cell(np.array([[20.4, 0.4]]))
    out = warp_grid(one_cell(rows[0], cols[0]), (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2), SPEC)
    (r, c), = zip(*np.nonzero(out))
    np.testing.assert_allclose(SPEC.cell_to_xy([r], [c])[0], [0.4, -20.4], atol=1e-9)  # -y: the right
    out = warp_grid(one_cell(rows[0], cols[0]), (0.0, 0.0, 0.0), (0.0, 0.0, -math.pi / 2), SPEC)
    (r, c), = zip(*np.nonzero(out))
    np.testing.assert_allclose(SPEC.cell_to_xy([r], [c])[0], [-0.4, 20.4], atol=1e-9)


def test_warp_matches_the_world_geometry_for_a_generic_pose():
    pose_a, pose_b = (10.0, 5.0, 0.3), (14.3, 7.1, 1.1)
    rng = np.random.default_rng(3)
    cells = rng.integers(20, 108, (40, 2))
    g = np.zeros(SPEC.shape, np.uint8)
    g[cells[:, 0], cells[:, 1]] = 1
    out = warp_grid(g, pose_a, pose_b, SPEC)
    xy_b = world_to_ego(ego_to_world(SPEC.cell_to_xy(cells[:, 0], cells[:, 1]), pose_a), pose_b)
    rb, cb = SPEC.xy_to_cell(xy_b)
    ok = SPEC.inside(rb, cb)
    k = np.ones((3, 3), np.uint8)
    target = np.zeros_like(g)
    target[rb[ok], cb[ok]] = 1
    # Nothing appears away from where geometry puts the cells (within one cell) ...
    assert np.all(out <= cv2.dilate(target, k))
    # ... and nearest-neighbour resampling under a rotation keeps most isolated cells.
    assert cv2.dilate(out, k)[rb[ok], cb[ok]].mean() >= 0.7


def test_warp_round_trip_is_exact_for_grid_aligned_moves():
    g = (np.random.default_rng(4).uniform(size=SPEC.shape) < 0.2).astype(np.uint8)
    a, b = (2.0, 1.0, 0.0), (2.0 + 4.0, 1.0 - 2.4, math.pi / 2)  # 5 and 3 cells, a quarter turn
    back = warp_grid(warp_grid(g, a, b, SPEC), b, a, SPEC)
    interior = warp_grid(warp_grid(np.ones_like(g), a, b, SPEC), b, a, SPEC).astype(bool)
    assert interior.mean() > 0.8
    np.testing.assert_array_equal(back[interior], g[interior])
    assert np.all(back[~interior] == 0)


def test_warp_round_trip_restores_interior_cells_for_a_generic_move():
    """Nearest-neighbour resampling there and back moves a cell by at most one cell in each
    direction, so cells whose 3x3 neighbourhood is uniform come back exactly."""
    rng = np.random.default_rng(5)
    g = np.kron(rng.integers(0, 2, (16, 16)), np.ones((8, 8))).astype(np.uint8)
    a, b = (10.0, 5.0, 0.3), (14.3, 7.1, 1.1)
    back = warp_grid(warp_grid(g, a, b, SPEC), b, a, SPEC)
    interior = cv2.erode(warp_grid(warp_grid(np.ones_like(g), a, b, SPEC), b, a, SPEC), np.ones((3, 3), np.uint8))
    k = np.ones((3, 3), np.uint8)
    uniform = (cv2.erode(g, k) == cv2.dilate(g, k)) & interior.astype(bool)
    assert uniform.mean() > 0.4
    np.testing.assert_array_equal(back[uniform], g[uniform])


def test_warp_channels_dtypes_and_batches():
    rng = np.random.default_rng(6)
    a, b = (0.0, 0.0, 0.0), (3.3, -1.2, 0.4)
    stack = (rng.uniform(size=(3, *SPEC.shape)) < 0.3).astype(np.uint8)
    out = warp_grid(stack, a, b, SPEC)
    assert out.shape == stack.shape and out.dtype == np.uint8
    for i in range(3):
        np.testing.assert_array_equal(out[i], warp_grid(stack[i], a, b, SPEC))
    for c in (2, 3, 4, 5, 8, 127, 128):  # OpenCV has channel-count specific kernels: all must agree
        np.testing.assert_array_equal(warp_grid(np.repeat(stack[:1], c, 0), a, b, SPEC)[-1], out[0])
    big = np.repeat(stack[:1], 600, axis=0)  # more than one cv2 call takes (512 or 128)
    out_big = warp_grid(big, a, b, SPEC)
    assert np.all(out_big == out[0])
    flags = warp_grid(stack[0].astype(bool), a, b, SPEC)
    assert flags.dtype == np.bool_ and np.array_equal(flags, out[0].astype(bool))
    soft = warp_grid(stack[0].astype(np.float32), a, b, SPEC, interpolation=cv2.INTER_LINEAR)
    assert soft.dtype == np.float32 and 0.0 <= soft.min() and soft.max() <= 1.0
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.1], [2.0, 1.0, 0.2]])
    many = warp_grids(stack, poses, b, SPEC)
    for t in range(3):
        np.testing.assert_array_equal(many[t], warp_grid(stack[t], poses[t], b, SPEC))
    # frames of several channels: each frame's channels warp together, as each channel alone
    layers = np.stack([stack, 1 - stack], 1)  # (T, 2, H, W)
    many = warp_grids(layers, poses, b, SPEC)
    assert many.shape == layers.shape
    for t in range(3):
        np.testing.assert_array_equal(many[t], warp_grid(layers[t], poses[t], b, SPEC))
        np.testing.assert_array_equal(many[t, 1], warp_grid(layers[t, 1], poses[t], b, SPEC))
    with pytest.raises(ValueError, match="finite"):
        warp_grids(stack, poses * np.array([1.0, np.nan, 1.0]), b, SPEC)
    # a frame at the destination pose is copied, not warped: the warp would give the same cells
    for pose_to in poses:
        for grids, interpolation in ((stack, cv2.INTER_NEAREST), (stack.astype(np.float32) * 0.7, cv2.INTER_LINEAR)):
            many = warp_grids(grids, poses, pose_to, SPEC, interpolation=interpolation)
            for t in range(3):
                np.testing.assert_array_equal(many[t], warp_grid(grids[t], poses[t], pose_to, SPEC,
                                                                 interpolation=interpolation))
    with pytest.raises(ValueError):
        warp_grid(np.zeros((10, 10), np.uint8), a, b, SPEC)
    with pytest.raises(ValueError):
        warp_grids(stack, poses[:2], b, SPEC)
    with pytest.raises(ValueError):
        warp_grid(stack[0].astype(np.int64), a, b, SPEC)


def test_warp_matrix_maps_cell_centres_between_frames():
    a, b = (1.0, 2.0, 0.5), (-3.0, 4.0, -1.0)
    m = warp_matrix(a, b, SPEC)
    r, c = np.array([10, 64, 100]), np.array([5, 70, 120])
    src = np.c_[c, r, np.ones(3)] @ m.T  # destination pixel (u, v) -> source pixel
    xy_dst = SPEC.cell_to_xy(r, c)
    xy_src = world_to_ego(ego_to_world(xy_dst, b), a)
    uv = np.c_[xy_src, np.ones(3)] @ SPEC.ego_to_pixel()[:2].T
    np.testing.assert_allclose(src, uv, atol=1e-9)


def test_overlapping_footprints_fill_their_union():
    """Two overlapping 10 m squares: every cell of either is occupied (fillPoly given both at
    once would leave their overlap empty)."""
    spec = GridSpec()
    a = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    b = a + 5.0
    both = rasterise_footprints(np.stack([a, b]), np.zeros(3), spec)
    union = np.maximum(rasterise_footprints(a, np.zeros(3), spec), rasterise_footprints(b, np.zeros(3), spec))
    assert np.array_equal(both, union) and both.sum() > rasterise_footprints(a, np.zeros(3), spec).sum()


def test_the_constant_velocity_prior_over_a_short_gap_moves_cells_as_far_as_over_a_frame():
    """A block moving 5 cells a 0.5 s frame: its flow from the frame 0.2 s before the newest
    (2 cells, recent_gap_frames=0.4) predicts the same future as the flow over the whole frame."""
    from observenet.perception.motion import constant_velocity

    def block(shift):
        g = np.zeros((64, 64), np.uint8)
        g[30 - shift:36 - shift, 20:23] = 1
        return g
    past = np.stack([block(0), block(5)])  # 0.5 s apart: 5 rows up
    short = constant_velocity(past, 3, recent=block(3), recent_gap_frames=0.4)
    frame = constant_velocity(past, 3)
    for j in range(3):
        rows = np.nonzero(short[j])[0]
        assert abs(rows.mean() - (32.5 - 5 * (j + 2))) <= 1.0, (j, rows.mean())
        assert abs(rows.mean() - np.nonzero(frame[j])[0].mean()) <= 1.0
    with pytest.raises(ValueError, match="recent_gap_frames"):
        constant_velocity(past, 3, recent=block(3), recent_gap_frames=0.0)
