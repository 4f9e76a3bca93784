"""Point-cloud filters of the paper's section III (eqs. 3-5) and the sensor -> ego transform.

All filters act on points in the ego frame: origin at the rear axle on the ground, +x forward,
+y left, z up (so z is the height above the road).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Roof height of the ego: VehicleParams().height_m of sim_pybullet (axle 0.05 + body centre
# 0.0625 + half body 0.0775 in URDF units, times the scale 8 = 1.52 m). A constant here because
# the perception stage must not import the simulator; tests check that the two agree.
EGO_ROOF_HEIGHT_M = 1.24 + 0.28
BACKENDS = ("voxel", "octomap")


@dataclass(frozen=True)
class PerceptionConfig:
    """Filtering and downsampling of one lidar sweep.

    max_distance_m: ``T_d`` of eq. 3: keep points with a Euclidean (3D) distance to the ego
        origin (rear axle, ground level) strictly below it.
    min_height_m, max_height_m: ``V_L``, ``V_H`` of eq. 4: keep ``V_L <= z <= V_H``; ``V_L``
        removes the road, ``V_H`` is the ego's roof height (pass
        ``VehicleParams(...).height_m`` for another vehicle).
    fov_half_deg: ``T_v`` of eq. 5. "Outside a 160 deg field of view from the front and rear"
        is read as two 160 deg cones, one centred on +x and one on -x: keep points whose
        azimuth ``a = atan2(y, x)`` about the ego origin has ``|a| <= T_v`` (front) or
        ``|a| >= 180 - T_v`` (rear), i.e. drop the two ``2 * (90 - T_v) = 20`` deg side wedges
        centred on +y and -y. Boundaries are kept; ``T_v = 90`` keeps every azimuth.
    backend: "voxel" (numpy) or "octomap" (pyoctomap OcTree); both give the same grid. The
        default is the faster one (``python -m observenet.perception.bench`` times both).
    voxel_m: leaf size of the voxel / octree stage; None: the grid resolution.
    """

    max_distance_m: float = 50.0  # T_d, eq. 3
    min_height_m: float = 0.25  # V_L, eq. 4, above the road
    max_height_m: float = EGO_ROOF_HEIGHT_M  # V_H, eq. 4: ego roof height above the ground
    fov_half_deg: float = 80.0  # T_v, eq. 5
    backend: str = "voxel"  # "voxel" | "octomap"
    voxel_m: float | None = None  # octree / voxel leaf size; None -> grid resolution

    def __post_init__(self) -> None:
        for name in ("max_distance_m", "min_height_m", "max_height_m", "fov_half_deg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(value):
                raise ValueError(f"PerceptionConfig.{name} must be a finite number, got {value!r}")
        if not self.max_distance_m > 0:
            raise ValueError(f"PerceptionConfig.max_distance_m must be > 0, got {self.max_distance_m}")
        if not self.max_height_m > self.min_height_m:
            raise ValueError(f"PerceptionConfig.max_height_m ({self.max_height_m}) must be > "
                             f"min_height_m ({self.min_height_m})")
        if not 0 < self.fov_half_deg <= 90:
            raise ValueError(f"PerceptionConfig.fov_half_deg must be in (0, 90], got {self.fov_half_deg}")
        if self.backend not in BACKENDS:
            raise ValueError(f"PerceptionConfig.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.voxel_m is not None:
            if isinstance(self.voxel_m, bool) or not isinstance(self.voxel_m, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(self.voxel_m) and self.voxel_m > 0):
                raise ValueError(f"PerceptionConfig.voxel_m must be None or a finite number > 0, "
                                 f"got {self.voxel_m!r}")


def _as_points(points: np.ndarray, name: str = "points_ego") -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        if pts.size == 0:
            return pts.reshape(0, 3)
        raise ValueError(f"{name} must have shape (N, 3), got {pts.shape}")
    return pts


def distance_mask(points_ego: np.ndarray, max_distance_m: float) -> np.ndarray:
    """Eq. 3: Euclidean distance to the ego origin < T_d."""
    p = _as_points(points_ego)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.einsum("ij,ij->i", p, p) < max_distance_m * max_distance_m


def height_mask(points_ego: np.ndarray, min_height_m: float, max_height_m: float) -> np.ndarray:
    """Eq. 4: V_L <= z <= V_H."""
    z = _as_points(points_ego)[:, 2]
    return (z >= min_height_m) & (z <= max_height_m)


def fov_mask(points_ego: np.ndarray, fov_half_deg: float) -> np.ndarray:
    """Eq. 5: |azimuth| <= T_v (front) or >= 180 - T_v (rear), azimuth about the ego origin.

    Evaluated as ``|y| <= tan(T_v) * |x|``, which is the same set without an arctan; points on
    the z axis (x = y = 0) are kept.
    """
    p = _as_points(points_ego)
    if fov_half_deg >= 90:
        return np.isfinite(p[:, 0]) & np.isfinite(p[:, 1])
    t = math.tan(math.radians(fov_half_deg))
    with np.errstate(over="ignore", invalid="ignore"):
        return np.abs(p[:, 1]) <= t * np.abs(p[:, 0])


def filter_points(points_ego: np.ndarray, config: PerceptionConfig) -> np.ndarray:
    """Boolean mask (N,) of the points that pass eqs. 3, 4 and 5; non-finite points fail."""
    p = _as_points(points_ego)
    return (distance_mask(p, config.max_distance_m)
            & height_mask(p, config.min_height_m, config.max_height_m)
            & fov_mask(p, config.fov_half_deg))


def sensor_to_ego(points_sensor: np.ndarray, mount_xyz: np.ndarray) -> np.ndarray:
    """Lidar points (N, 3) in the sensor frame -> ego frame: the sensor's axes are aligned with
    the vehicle base frame (``Lidar.mount_xyz`` is its position there), so this is a shift."""
    p = _as_points(points_sensor, "points_sensor")
    mount = np.asarray(mount_xyz, dtype=np.float64).reshape(-1)
    if mount.shape != (3,):
        raise ValueError(f"mount_xyz must have 3 elements, got shape {mount.shape}")
    return p + mount
