"""360-degree multi-channel lidar cast with PyBullet's ``rayTestBatch``.

Rays are defined once in the vehicle's base frame and cast with ``parentObjectUniqueId``, so
PyBullet applies the body pose (roll and pitch included) and no per-call transform of 10^4 rays
is needed in Python. The ego body is excluded with a collision-filter bit rather than by
post-filtering, so rays pass through it to whatever lies behind.
"""

from __future__ import annotations

from dataclasses import dataclass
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

    def directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, (channels * azimuth_steps, 3), row-major
        over (channel, azimuth); azimuth 0 looks along +x, counter-clockwise."""
        el = np.deg2rad(np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.channels))
        az = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        el, az = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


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


class Lidar:
    """A lidar mounted on the roof of ``vehicle`` above its body centre."""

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
        ends = self.mount_xyz + self.directions * cfg.max_range_m
        n = cfg.n_rays
        # Contiguous float64 arrays: PyBullet parses them faster than lists (measured 5.5 vs
        # 6.3 ms for 11,520 rays in an empty world).
        self._batches = [(slice(i, min(i + MAX_RAYS_PER_BATCH, n)),
                          np.ascontiguousarray(np.broadcast_to(self.mount_xyz, (min(i + MAX_RAYS_PER_BATCH, n) - i, 3))),
                          np.ascontiguousarray(ends[i:i + MAX_RAYS_PER_BATCH]))
                         for i in range(0, n, MAX_RAYS_PER_BATCH)]
        body = vehicle.body_id
        for link in range(-1, p.getNumJoints(body, physicsClientId=self.client)):
            p.setCollisionFilterGroupMask(body, link, EGO_GROUP, 0x7FFFFFFF,
                                          physicsClientId=self.client)

    def cast_raw(self) -> list[tuple]:
        """The bare ``rayTestBatch`` calls, results concatenated (used by the benchmark)."""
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
        n = cfg.n_rays
        ids = np.fromiter(map(_hit_id, raw), dtype=np.int32, count=n)
        frac = np.fromiter(map(_hit_fraction, raw), dtype=np.float64, count=n)
        hit = ids >= 0
        ranges = np.full(n, np.inf)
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
