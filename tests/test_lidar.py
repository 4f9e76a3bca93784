"""The rayTestBatch lidar: ray geometry, ego exclusion, ranges, batching, noise and misses."""

from __future__ import annotations

import numpy as np
import pytest

from sim_pybullet.layout import Box, Layout
from sim_pybullet.lidar import MAX_RAYS_PER_BATCH, Lidar, LidarConfig
from sim_pybullet.state import EgoState
from sim_pybullet.world import World

BOX_FACE_X_M = 10.0  # near face of the test box, 10 m ahead of the ego's rear axle
RANGE_TOL_M = 0.05  # rays hit primitive shapes: only the car's settling on its tyres moves them


def settled(world: World, ticks: int = 3) -> None:
    for _ in range(ticks):
        world.step()


@pytest.fixture
def box_world():
    """Ego at the origin facing +x, a 4 m tall, 6 m wide box whose face is at x = 10 m."""
    box = Box(BOX_FACE_X_M + 0.5, 0.0, 0.0, 1.0, 6.0, 4.0, "building")
    with World(Layout(boxes=[box])) as w:
        ego = w.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0), name="ego")
        settled(w)
        yield w, ego


@pytest.fixture
def empty_world():
    with World(Layout()) as w:
        ego = w.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0), name="ego")
        settled(w)
        yield w, ego


@pytest.mark.parametrize("channels, azimuth", [(16, 720), (1, 8), (5, 90)])
def test_ray_count_and_unit_directions(channels, azimuth):
    cfg = LidarConfig(channels=channels, azimuth_steps=azimuth, min_elevation_deg=-20.0, max_elevation_deg=10.0)
    d = cfg.directions()
    assert cfg.n_rays == channels * azimuth == len(d)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    el = np.rad2deg(np.arcsin(d[:, 2])).reshape(channels, azimuth)
    expected = np.linspace(-20.0, 10.0, channels)
    np.testing.assert_allclose(el, np.repeat(expected[:, None], azimuth, 1), atol=1e-9)
    az = np.arctan2(d[:, 1], d[:, 0]).reshape(channels, azimuth)[0] % (2 * np.pi)
    np.testing.assert_allclose(az, np.arange(azimuth) * 2 * np.pi / azimuth, atol=1e-9)


@pytest.mark.parametrize("kwargs", [dict(channels=0), dict(azimuth_steps=0), dict(max_range_m=0.0),
                                    dict(range_noise_std_m=-0.1)])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        LidarConfig(**kwargs)


def test_box_ahead_hit_at_right_range_and_ego_excluded(box_world):
    world, ego = box_world
    lidar = Lidar(ego)
    scan = lidar.scan()
    cfg = lidar.config
    assert scan.ranges_m.shape == scan.body_ids.shape == (cfg.channels, cfg.azimuth_steps)
    # Downward channels would hit the ego's own roof (sensor 0.25 m above it) without the filter.
    assert not np.any(scan.body_ids == ego.body_id)
    assert ego.body_id not in scan.point_body_ids
    box_id = world.static_ids[0]
    T = scan.sensor_to_world
    mount_x, mount_z = T[0, 3], T[2, 3]
    el = np.deg2rad(np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.channels))
    horizontal = int(np.argmin(np.abs(el)))  # -1 deg of the default 16 channels
    expected = (BOX_FACE_X_M - mount_x) / np.cos(el[horizontal])
    assert scan.body_ids[horizontal, 0] == box_id
    assert scan.ranges_m[horizontal, 0] == pytest.approx(expected, abs=RANGE_TOL_M)
    # Every channel whose ray meets the face below the box's top: the same geometry.
    d = BOX_FACE_X_M - mount_x
    z_hit = mount_z + d * np.tan(el)
    on_face = (z_hit > 0.05) & (z_hit < 3.95)
    assert on_face.sum() >= 10
    np.testing.assert_allclose(scan.ranges_m[on_face, 0], d / np.cos(el[on_face]), atol=RANGE_TOL_M)
    assert np.all(scan.body_ids[on_face, 0] == box_id)


def test_points_world_land_on_box_face(box_world):
    world, ego = box_world
    scan = Lidar(ego).scan()
    pts = scan.points_world()
    assert pts.shape == scan.points.shape == (len(scan.point_body_ids), 3)
    on_box = pts[scan.point_body_ids == world.static_ids[0]]
    assert len(on_box) > 100
    # Rays from the sensor can only reach the near face (x = 10 m), |y| <= 3 m, 0 <= z <= 4 m.
    np.testing.assert_allclose(on_box[:, 0], BOX_FACE_X_M, atol=RANGE_TOL_M)
    assert np.all(np.abs(on_box[:, 1]) <= 3.0 + RANGE_TOL_M)
    assert np.all((on_box[:, 2] >= -RANGE_TOL_M) & (on_box[:, 2] <= 4.0 + RANGE_TOL_M))
    # Ground hits land on the ground plane.
    ground = pts[scan.point_body_ids == world.ground_id]
    assert len(ground) > 100
    np.testing.assert_allclose(ground[:, 2], 0.0, atol=RANGE_TOL_M)


def test_more_rays_than_one_batch(empty_world):
    world, ego = empty_world
    # 32 x 720 = 23040 rays: two rayTestBatch calls. All point down steeply enough to hit the
    # ground within range, so every ray of the second batch must come back as a hit.
    cfg = LidarConfig(channels=32, azimuth_steps=720, min_elevation_deg=-30.0, max_elevation_deg=-4.0)
    assert cfg.n_rays > MAX_RAYS_PER_BATCH
    lidar = Lidar(ego, cfg)
    assert len(lidar.cast_raw()) == cfg.n_rays
    scan = lidar.scan()
    assert scan.ranges_m.shape == (32, 720)
    assert np.all(scan.body_ids == world.ground_id)
    assert len(scan.points) == cfg.n_rays
    h = scan.sensor_to_world[2, 3]
    el = np.deg2rad(np.linspace(-30.0, -4.0, 32))
    expected = np.repeat((h / np.sin(-el))[:, None], 720, 1)
    np.testing.assert_allclose(scan.ranges_m, expected, atol=RANGE_TOL_M)


def test_range_noise_needs_rng_and_is_reproducible(box_world):
    _, ego = box_world
    cfg = LidarConfig(channels=4, azimuth_steps=90, range_noise_std_m=0.05)
    with pytest.raises(ValueError):
        Lidar(ego, cfg)
    a = Lidar(ego, cfg, rng=np.random.default_rng(7)).scan()
    b = Lidar(ego, cfg, rng=np.random.default_rng(7)).scan()
    c = Lidar(ego, cfg, rng=np.random.default_rng(8)).scan()
    clean = Lidar(ego, LidarConfig(channels=4, azimuth_steps=90)).scan()
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
    assert not np.array_equal(a.ranges_m, c.ranges_m)
    hit = np.isfinite(clean.ranges_m)
    np.testing.assert_array_equal(np.isfinite(a.ranges_m), hit)  # noise does not create hits
    err = a.ranges_m[hit] - clean.ranges_m[hit]
    assert hit.sum() > 50
    assert 0.03 < np.std(err) < 0.07  # about the configured 0.05 m
    assert np.all(np.abs(err) < 5 * 0.05)


def test_misses_are_inf_with_body_minus_one(empty_world):
    _, ego = empty_world
    cfg = LidarConfig(channels=8, azimuth_steps=36, min_elevation_deg=-15.0, max_elevation_deg=15.0)
    scan = Lidar(ego, cfg).scan()
    up = np.linspace(-15.0, 15.0, 8) >= 0.0  # nothing above the horizon in an empty world
    assert np.all(np.isinf(scan.ranges_m[up])) and np.all(scan.body_ids[up] == -1)
    miss = scan.body_ids == -1
    np.testing.assert_array_equal(np.isinf(scan.ranges_m), miss)
    assert np.all(scan.ranges_m[~miss] <= cfg.max_range_m)
    assert len(scan.points) == (~miss).sum() == len(scan.point_body_ids)
    assert -1 not in scan.point_body_ids


def test_other_car_is_seen(empty_world):
    world, ego = empty_world
    other = world.add_vehicle(EgoState(0.0, 4.0, 0.0, 0.0), name="other")  # next lane, left
    settled(world)
    scan = Lidar(ego, LidarConfig(channels=8, azimuth_steps=180)).scan()
    assert other.body_id in scan.point_body_ids
    pts = scan.points_world()[scan.point_body_ids == other.body_id]
    # On the other car's body box: its near side is at y = 4 - 1.16 m.
    assert pts[:, 1].min() == pytest.approx(4.0 - other.params.width_m / 2, abs=RANGE_TOL_M)
    assert np.all(pts[:, 2] <= other.params.height_m + RANGE_TOL_M)


def test_scan_follows_vehicle_pose(box_world):
    """Rays are cast in the body frame: with the ego turned to face +y, 5 m short of the box
    face in x, the box appears on its right (azimuth -90 deg) at 5 m."""
    world, ego = box_world
    c = ego.params.centre_offset_m
    ego.reset(EgoState(BOX_FACE_X_M - 5.0, -c, 0.0, np.pi / 2))  # sensor at (5, 0)
    settled(world)
    cfg = LidarConfig(channels=16, azimuth_steps=360)
    scan = Lidar(ego, cfg).scan()
    el = np.deg2rad(np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.channels))
    ch = int(np.argmin(np.abs(el)))
    right = 270  # azimuth index of -90 deg at 1 deg steps
    assert scan.body_ids[ch, right] == world.static_ids[0]
    assert scan.ranges_m[ch, right] == pytest.approx(5.0 / np.cos(el[ch]), abs=RANGE_TOL_M)
    assert scan.body_ids[ch, 90] == -1  # nothing on its left


def _brute_sup(origin, d, max_range, region, n=100_001):
    """Largest sampled r in [0, max_range] with origin + r d inside the region, -inf if none."""
    r = np.linspace(0.0, max_range, n)
    p = origin + r[:, None] * d
    ok = (p[:, 2] >= region.min_z_m) & (p[:, 2] <= region.max_z_m) & \
         (np.einsum("ij,ij->i", p, p) < region.max_distance_m ** 2)
    if region.fov_half_deg < 90:
        ok &= np.abs(p[:, 1]) <= np.tan(np.deg2rad(region.fov_half_deg)) * np.abs(p[:, 0])
    return r[ok].max() if ok.any() else -np.inf


def test_region_limits_match_brute_force():
    from sim_pybullet.lidar import RayRegion, _region_sup

    rng = np.random.default_rng(0)
    for _ in range(150):
        origin = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0, 3)])
        d = rng.normal(size=3) * [1, 1, 0.3]
        d /= np.linalg.norm(d)
        region = RayRegion(rng.uniform(0, 1), rng.uniform(1, 2.5), rng.uniform(5, 60),
                           float(rng.choice([30.0, 80.0, 89.0, 90.0])))
        with np.errstate(all="ignore"):
            got = _region_sup(origin, d[None], 50.0, region)[0]
        want = _brute_sup(origin, d, 50.0, region)
        assert np.isinf(got) == np.isinf(want)
        if np.isfinite(want):  # the sampling's resolution: 0.5 mm
            assert got == pytest.approx(want, abs=1e-3)


def test_ray_limits_of_the_perception_band():
    """Sensor 1.77 m up, band 0.25..1.52 m: no upward or level channel can end in the band,
    a downward one only up to where it leaves it (or to the distance limit); the side wedges
    outside the +-80 deg cones keep only the rays that reach the band near the ego."""
    from sim_pybullet.lidar import RayRegion, ray_limits

    cfg = LidarConfig()
    mount = np.array([1.3, 0.0, 1.77])
    region = RayRegion(0.25, 1.52, 50.0, 80.0, margin_deg=0.0, margin_m=0.0)
    lim = ray_limits(cfg, mount, region).reshape(cfg.channels, cfg.azimuth_steps)
    el = np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.channels)
    assert np.all(lim[el >= 0] == 0)
    front = lim[el < 0, 0]  # straight ahead: the band's floor, or |p| < 50 m
    s = np.sin(np.deg2rad(-el[el < 0]))
    c = np.cos(np.deg2rad(el[el < 0]))
    floor = (1.77 - 0.25) / s
    dist = -(1.3 * c + 1.77 * -s) + np.sqrt((1.3 * c - 1.77 * s) ** 2 - (1.3 ** 2 + 1.77 ** 2 - 50 ** 2))
    np.testing.assert_allclose(front, np.minimum(floor, dist), rtol=1e-9)
    # -1 deg reaches the band 14.3 m out; at 86..94 deg (and 266..274) a point that far lies
    # outside the cones about the rear axle (at 90 deg: beyond 1.3 tan(80 deg) = 7.4 m)
    az = np.arange(cfg.azimuth_steps) * 0.5
    side = (np.abs(az - 90) <= 4) | (np.abs(az - 270) <= 4)
    assert np.all(lim[el == -1.0][0][side] == 0)
    assert np.all(lim[el == -15.0][0] > 0)
    assert 0.45 < (lim > 0).mean() < 0.5
    # margins only add rays
    wide = ray_limits(cfg, mount, RayRegion(0.25, 1.52, 50.0, 80.0, margin_deg=1.0, margin_m=0.1))
    assert np.all(wide >= lim.reshape(-1))


def test_culled_scan_casts_fewer_rays_and_keeps_their_hits(box_world):
    from sim_pybullet.lidar import RayRegion

    _, ego = box_world
    full = Lidar(ego, LidarConfig())
    region = RayRegion(0.25, 1.52, 50.0, 80.0)
    culled = Lidar(ego, LidarConfig(region=region))
    assert culled.n_cast < 0.52 * full.n_cast
    a, b = full.scan(), culled.scan()
    assert b.ranges_m.shape == a.ranges_m.shape
    cast = np.zeros(a.ranges_m.size, bool)
    cast[culled.cast_index] = True
    np.testing.assert_array_equal(b.ranges_m.reshape(-1)[cast], a.ranges_m.reshape(-1)[cast])
    np.testing.assert_array_equal(b.body_ids.reshape(-1)[cast], a.body_ids.reshape(-1)[cast])
    assert np.all(np.isinf(b.ranges_m.reshape(-1)[~cast])) and np.all(b.body_ids.reshape(-1)[~cast] == -1)
    assert len(b.points) == len(b.point_body_ids) == int((b.body_ids >= 0).sum())
    # the box face 10 m ahead is hit by the kept rays; nothing upward is cast
    el = np.linspace(-15.0, 15.0, 16)
    assert np.all(b.body_ids[el > 0] == -1)
    assert np.any(a.body_ids[el > 0] >= 0)  # ... though the full scan sees the box there


def test_culled_scan_with_noise_is_reproducible(box_world):
    from sim_pybullet.lidar import RayRegion

    _, ego = box_world
    cfg = LidarConfig(range_noise_std_m=0.05, region=RayRegion(0.25, 1.52, 50.0, 80.0))
    a = Lidar(ego, cfg, rng=np.random.default_rng(7)).scan()
    b = Lidar(ego, cfg, rng=np.random.default_rng(7)).scan()
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)


@pytest.mark.parametrize("kwargs", [dict(min_z_m=2.0, max_z_m=1.0), dict(max_distance_m=0.0),
                                    dict(fov_half_deg=0.0), dict(fov_half_deg=91.0), dict(margin_deg=-1.0)])
def test_region_rejects_bad_values(kwargs):
    from sim_pybullet.lidar import RayRegion

    with pytest.raises(ValueError):
        RayRegion(**kwargs)
