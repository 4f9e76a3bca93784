"""360-degree multi-channel lidar cast with PyBullet's ``rayTestBatch``.

Rays are defined once in the vehicle's base frame and cast with ``parentObjectUniqueId``, so
PyBullet applies the body pose (roll and pitch included) and no per-call transform of 10^4 rays
is needed in Python. The ego body is excluded with a collision-filter bit rather than by
post-filtering, so rays pass through it to whatever lies behind.

Ray culling (optional, ``LidarConfig(region=RayRegion(...))``): a consumer that keeps only the
points inside a region of the vehicle frame (a height band, a distance and azimuth cones, as
the perception filters of ``observenet.perception`` do) need not cast the rays that cannot end
in that region. ``ray_limits`` computes, per ray, the largest range at which a point on it can
lie inside the region; rays with none are not cast and come back as misses (range ``inf``,
body -1). The others are cast exactly as without culling - same start, same full-length end -
so they report the same hits, bit for bit (casting each only up to its limit would move hits by
rounding, measured up to 5e-12 m, for about 8% less cast time). Points are in the sensor frame, whose
axes are the vehicle body's, so the region is fixed to the body and body pitch and roll do not
change which rays matter; ``RayRegion.margin_deg`` still widens every ray's limit to all
directions within that angle of it, as a safeguard. Range noise is drawn per hit of a cast
ray, so culling changes the noise draws (deterministically): with noise, culled and uncut
scans are equally distributed, not equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from operator import itemgetter

import numpy as np
import pybullet as p

from .vehicle import Vehicle

MAX_RAYS_PER_BATCH = 16000  # PyBullet rejects batches of 16384 rays or more
EGO_GROUP = 0x4  # collision-filter group bit reserved for the lidar's own vehicle
RAY_MASK = 0x7FFFFFFF ^ EGO_GROUP  # rays hit every group but the ego's
_hit_id = itemgetter(0)
_hit_fraction = itemgetter(2)


@dataclass(frozen=True)
class RayRegion:
    """The part of the vehicle base frame (ground level under the rear axle, x forward, y left,
    z up) where a consumer of the scan keeps points; points elsewhere are dropped by it, so rays
    that cannot end there need not be cast.

    min_z_m, max_z_m: keep ``min_z <= z <= max_z``.
    max_distance_m: keep points with ``|p| < max_distance`` (3D, from the frame's origin).
    fov_half_deg: keep azimuths ``a = atan2(y, x)`` about the frame's origin with ``|a| <= T``
        or ``|a| >= 180 - T`` (front and rear cones); 90 keeps every azimuth.
    margin_deg: each ray's limit is the largest over the directions within this angle of it in
        elevation and azimuth (a safeguard; the region is fixed to the body, see the module).
    margin_m: added to every ray's limit (``ray_limits``) before it is compared with 0: rays
        that reach the region's boundary only within rounding are cast too. Range noise adds
        6 sigma (a noisy hit just outside may move inside).
    """

    min_z_m: float = -math.inf
    max_z_m: float = math.inf
    max_distance_m: float = math.inf
    fov_half_deg: float = 90.0
    margin_deg: float = 1.0
    margin_m: float = 0.1

    def __post_init__(self) -> None:
        if not self.max_z_m >= self.min_z_m:
            raise ValueError(f"RayRegion: max_z_m ({self.max_z_m}) must be >= min_z_m ({self.min_z_m})")
        if not self.max_distance_m > 0:
            raise ValueError(f"RayRegion.max_distance_m must be > 0, got {self.max_distance_m}")
        if not 0 < self.fov_half_deg <= 90:
            raise ValueError(f"RayRegion.fov_half_deg must be in (0, 90], got {self.fov_half_deg}")
        if not (self.margin_deg >= 0 and self.margin_m >= 0):
            raise ValueError(f"RayRegion: margins must be >= 0, got {self.margin_deg} deg, {self.margin_m} m")


@dataclass(frozen=True)
class LidarConfig:
    """Sensor geometry; angles in degrees as data sheets give them.

    Defaults resemble a 16-channel automotive lidar at 0.5 degree azimuth steps.
    """

    channels: int = 16
    azimuth_steps: int = 720
    min_elevation_deg: float = -15.0
    max_elevation_deg: float = 15.0
    max_range_m: float = 50.0
    mount_height_m: float = 0.25  # above the roof
    range_noise_std_m: float = 0.0
    num_threads: int = 0  # 0: let Bullet decide
    # cast only the rays that can end in this region of the vehicle base frame (ray_limits);
    # the others come back as misses. None: every ray.
    region: RayRegion | None = None

    def __post_init__(self) -> None:
        if self.channels < 1 or self.azimuth_steps < 1:
            raise ValueError(f"LidarConfig: channels and azimuth_steps must be >= 1, "
                             f"got {self.channels}, {self.azimuth_steps}")
        if not self.max_range_m > 0:
            raise ValueError(f"LidarConfig.max_range_m must be > 0, got {self.max_range_m}")
        if self.range_noise_std_m < 0:
            raise ValueError(f"LidarConfig.range_noise_std_m must be >= 0, got {self.range_noise_std_m}")

    @property
    def n_rays(self) -> int:
        return self.channels * self.azimuth_steps

    def elevation_rad(self) -> np.ndarray:
        """(channels,) the channels' elevations, lowest first."""
        return np.deg2rad(np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.channels))

    def directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, (channels * azimuth_steps, 3), row-major
        over (channel, azimuth); azimuth 0 looks along +x, counter-clockwise."""
        el = self.elevation_rad()
        az = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        el, az = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def _region_sup(origin: np.ndarray, d: np.ndarray, max_range_m: float, region: RayRegion) -> np.ndarray:
    """(N,) the largest r in [0, max_range] with ``origin + r * d`` inside ``region`` (the
    closure of it), -inf where there is none; ``d`` (N, 3) unit directions."""
    n = len(d)
    lo = np.zeros(n)
    hi = np.full(n, float(max_range_m))
    # height band: origin_z + r * dz in [min_z, max_z]
    oz, dz = origin[2], d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (region.min_z_m - oz) / dz
        b = (region.max_z_m - oz) / dz
    flat = dz == 0
    inside = region.min_z_m <= oz <= region.max_z_m
    lo = np.maximum(lo, np.where(flat, 0.0 if inside else np.inf, np.minimum(a, b)))
    hi = np.minimum(hi, np.where(flat, np.inf if inside else -np.inf, np.maximum(a, b)))
    # distance: |origin + r d|^2 <= D^2, i.e. r^2 + 2 r (o.d) + |o|^2 - D^2 <= 0
    if math.isfinite(region.max_distance_m):
        od = d @ origin
        disc = od * od - (origin @ origin - region.max_distance_m ** 2)
        root = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(disc < 0, np.inf, np.maximum(lo, -od - root))
        hi = np.minimum(hi, -od + root)
    if region.fov_half_deg >= 90:
        return np.where(lo <= hi, hi, -np.inf)
    # field of view: |oy + r dy| <= t |ox + r dx|. Both sides are linear between the ranges
    # where ox + r dx or oy + r dy change sign: on each piece it is one linear inequality.
    t = math.tan(math.radians(region.fov_half_deg))
    ox, oy, dx, dy = origin[0], origin[1], d[:, 0], d[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        bx = np.where(dx != 0, -ox / dx, np.inf)
        by = np.where(dy != 0, -oy / dy, np.inf)
    cuts = np.sort(np.stack([lo, np.clip(bx, lo, hi), np.clip(by, lo, hi), hi], 1), axis=1)
    best = np.full(n, -np.inf)
    for k in range(3):
        a, b = cuts[:, k], cuts[:, k + 1]
        ok = a <= b
        mid = np.where(ok, 0.5 * (a + b), 0.0)
        sx = np.where(ox + mid * dx >= 0, 1.0, -1.0)
        sy = np.where(oy + mid * dy >= 0, 1.0, -1.0)
        # sy (oy + r dy) <= t sx (ox + r dx)  <=>  r * kk <= c
        kk = sy * dy - t * sx * dx
        c = t * sx * ox - sy * oy
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = c / kk
        seg_lo = np.where(kk < 0, np.maximum(a, bound), a)
        seg_hi = np.where(kk > 0, np.minimum(b, bound), b)
        seg_ok = ok & (seg_lo <= seg_hi) & ((kk != 0) | (c >= 0))
        best = np.where(seg_ok, np.maximum(best, seg_hi), best)
    return np.where(lo <= hi, best, -np.inf)


def ray_limits(config: LidarConfig, mount_xyz: np.ndarray, region: RayRegion) -> np.ndarray:
    """(n_rays,) per ray of ``config`` (cast from ``mount_xyz`` in the vehicle base frame,
    row-major over (channel, azimuth)): the largest range at which a point on it, or on a ray
    within ``margin_deg`` of it, lies in ``region``, plus ``margin_m`` (and 6 range-noise
    sigmas), capped at ``max_range_m``; 0 for the rays that cannot end in the region.

    ``Lidar`` casts the rays with a limit > 0 (at full length); a hit of a ray with limit 0 -
    and a hit of any ray beyond its limit - would be outside the region. Exact geometry: the
    region is an intersection of a slab, a ball and two cones, and along a ray each is an
    interval (the cones piecewise), computed in closed form.
    """
    origin = np.asarray(mount_xyz, dtype=np.float64).reshape(3)
    el0 = config.elevation_rad()
    az0 = np.arange(config.azimuth_steps) * (2 * np.pi / config.azimuth_steps)
    m = math.radians(region.margin_deg)
    offsets = (-m, 0.0, m) if m > 0 else (0.0,)
    best = np.full(config.n_rays, -np.inf)
    for de in offsets:
        for da in offsets:
            el, az = np.meshgrid(np.clip(el0 + de, -np.pi / 2, np.pi / 2), az0 + da, indexing="ij")
            d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                best = np.maximum(best, _region_sup(origin, d, config.max_range_m, region))
    pad = region.margin_m + 6.0 * config.range_noise_std_m  # noise: a hit past the edge may fall inside
    return np.where(np.isfinite(best), np.minimum(best + pad, config.max_range_m), 0.0)


@dataclass(frozen=True)
class LidarScan:
    """One sweep.

    ranges_m: (C, A) range per ray, ``inf`` where nothing was hit within range.
    body_ids: (C, A) PyBullet body hit by each ray, -1 for none.
    points: (N, 3) hit points in the sensor frame (x forward, y left, z up), N hits.
    point_body_ids: (N,) body hit by each point.
    sensor_to_world: (4, 4) homogeneous pose of the sensor at the time of the cast.
    mount_xyz: (3,) the sensor's position in the vehicle base frame (ground level under the
        rear axle, axes aligned with the sensor's): ``points + mount_xyz`` is the ego frame.
    """

    ranges_m: np.ndarray
    body_ids: np.ndarray
    points: np.ndarray
    point_body_ids: np.ndarray
    sensor_to_world: np.ndarray
    mount_xyz: np.ndarray

    def points_world(self) -> np.ndarray:
        """(N, 3) hit points in the world frame."""
        R, t = self.sensor_to_world[:3, :3], self.sensor_to_world[:3, 3]
        return self.points @ R.T + t


@lru_cache(maxsize=16)
def _cast_index(config: LidarConfig, mount_xyz: tuple[float, float, float]) -> np.ndarray:
    """Indices of the rays to cast (ray order), once per config and mount (an episode builds a
    new Lidar; the geometry takes ~30 ms)."""
    index = np.flatnonzero(ray_limits(config, np.array(mount_xyz), config.region) > 0)
    index.setflags(write=False)
    return index


class Lidar:
    """A lidar mounted on the roof of ``vehicle`` above its body centre.

    With ``config.region`` set it casts only the rays that can end inside that region of the
    vehicle base frame (``RayRegion``, ``ray_limits``); the others come back as misses.
    """

    def __init__(self, vehicle: Vehicle, config: LidarConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.config = config or LidarConfig()
        cfg = self.config
        if cfg.range_noise_std_m > 0 and rng is None:
            raise ValueError("a lidar with range noise needs an explicit np.random.Generator")
        self.vehicle = vehicle
        self.rng = rng
        self.client = vehicle.client
        pr = vehicle.params
        # Base frame of the racecar: ground level under the rear axle.
        self.mount_xyz = np.array([pr.centre_offset_m, 0.0, pr.height_m + cfg.mount_height_m])
        self.directions = cfg.directions()
        # cast_index: the rays cast, in ray order; None: all of them.
        self.cast_index: np.ndarray | None = None
        if cfg.region is not None:
            self.cast_index = _cast_index(cfg, tuple(self.mount_xyz.tolist()))
        cast_dirs = self.directions if self.cast_index is None else self.directions[self.cast_index]
        ends = self.mount_xyz + cast_dirs * cfg.max_range_m  # full length: hits as an uncut scan's
        m = len(cast_dirs)
        # Contiguous float64 arrays: PyBullet parses them faster than lists (measured 5.5 vs
        # 6.3 ms for 11,520 rays in an empty world).
        self._batches = [(slice(i, min(i + MAX_RAYS_PER_BATCH, m)),
                          np.ascontiguousarray(np.broadcast_to(self.mount_xyz, (min(i + MAX_RAYS_PER_BATCH, m) - i, 3))),
                          np.ascontiguousarray(ends[i:i + MAX_RAYS_PER_BATCH]))
                         for i in range(0, m, MAX_RAYS_PER_BATCH)]
        self.n_cast = m
        body = vehicle.body_id
        for link in range(-1, p.getNumJoints(body, physicsClientId=self.client)):
            p.setCollisionFilterGroupMask(body, link, EGO_GROUP, 0x7FFFFFFF,
                                          physicsClientId=self.client)

    def cast_raw(self) -> list[tuple]:
        """The bare ``rayTestBatch`` calls of the cast rays, results concatenated (used by the
        benchmark)."""
        out: list[tuple] = []
        for _, starts, ends in self._batches:
            out.extend(p.rayTestBatch(starts, ends, numThreads=self.config.num_threads,
                                      parentObjectUniqueId=self.vehicle.body_id,
                                      parentLinkIndex=-1, collisionFilterMask=RAY_MASK,
                                      physicsClientId=self.client))
        return out

    def scan(self) -> LidarScan:
        cfg = self.config
        raw = self.cast_raw()
        m = self.n_cast
        ids = np.fromiter(map(_hit_id, raw), dtype=np.int32, count=m)
        frac = np.fromiter(map(_hit_fraction, raw), dtype=np.float64, count=m)
        if self.cast_index is not None:  # back to every ray, the others as misses
            all_ids = np.full(cfg.n_rays, -1, dtype=np.int32)
            all_ids[self.cast_index] = ids
            all_frac = np.ones(cfg.n_rays)
            all_frac[self.cast_index] = frac
            ids, frac = all_ids, all_frac
        hit = ids >= 0
        ranges = np.full(cfg.n_rays, np.inf)
        ranges[hit] = frac[hit] * cfg.max_range_m
        if cfg.range_noise_std_m > 0:
            ranges[hit] = np.clip(ranges[hit] + self.rng.normal(0.0, cfg.range_noise_std_m, int(hit.sum())),
                                  0.0, cfg.max_range_m)
        points = self.directions[hit] * ranges[hit, None]
        return LidarScan(ranges.reshape(cfg.channels, cfg.azimuth_steps),
                         ids.reshape(cfg.channels, cfg.azimuth_steps), points, ids[hit],
                         self.sensor_to_world(), self.mount_xyz)

    def sensor_to_world(self) -> np.ndarray:
        pos, quat = p.getBasePositionAndOrientation(self.vehicle.body_id, physicsClientId=self.client)
        R = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.asarray(pos) + R @ self.mount_xyz
        return T
