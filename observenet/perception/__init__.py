"""Perception: lidar sweep -> filtered cloud (eqs. 3-5) -> voxels / OcTree -> top-view
ego-centred occupancy grid, plus the ego-motion warping of grids between frames.

The same ``Perception`` object builds the grids for dataset generation, training and the
closed loop::

    lidar = Lidar(scenario.ego)
    scan = lidar.scan()
    perception = Perception()                       # GridSpec(), PerceptionConfig()
    grid = perception.occupancy(sensor_to_ego(scan.points, lidar.mount_xyz))  # (128, 128) uint8

Pipeline: ``filter_points`` keeps the points that pass eqs. 3-5; the backend quantises them to
cubic voxels of ``voxel_m`` (default: the grid resolution) - numpy ``np.unique`` on packed keys
("voxel") or a pyoctomap ``OcTree`` ("octomap") - and the centres of the occupied voxels are
projected to the grid (a cell is 1 when it holds an occupied voxel centre). Both backends give
the same grid; "voxel" is the default because it is faster (``python -m
observenet.perception.bench``). With ``voxel_m`` equal to the resolution and the default grid
the voxel boundaries coincide with the cell boundaries, so the grid is also exactly "cells
holding a filtered point".
"""

from __future__ import annotations

import numpy as np

from .filters import EGO_ROOF_HEIGHT_M, PerceptionConfig, filter_points, sensor_to_ego
from .grid import (GridSpec, ego_to_world, rasterise_footprints, rasterise_points, rasterise_route,
                   world_to_ego)
from .octree import build_octree, occupied_leaf_centres, require_pyoctomap
from .voxel import KEY_OFFSET, occupied_voxel_centres, voxel_centres, voxel_keys
from .warp import warp_grid, warp_grids

OCTOMAP_MAX_KEY = 1 << 15  # OctoMap's 16-bit keys: +-32768 voxels around the origin


class Perception:
    """Lidar points in the ego frame -> (H, W) uint8 occupancy grid of ``grid``.

    ``occupancy_with_octree(points_ego)`` gives, with the octomap backend, the grid and the
    sweep's OcTree in the ego frame, built once (filtered points inserted as hits;
    ``.writeBinary('x.bt')`` saves it, converted to maximum likelihood and pruned first, as
    OctoMap's writeBinary does).
    """

    def __init__(self, grid: GridSpec = GridSpec(), config: PerceptionConfig = PerceptionConfig()):
        if not isinstance(grid, GridSpec):
            raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
        if not isinstance(config, PerceptionConfig):
            raise TypeError(f"config must be a PerceptionConfig, got {type(config).__name__}")
        self.grid = grid
        self.config = config
        self.voxel_m = float(config.voxel_m if config.voxel_m is not None else grid.resolution_m)
        reach = config.max_distance_m / self.voxel_m
        limit = OCTOMAP_MAX_KEY if config.backend == "octomap" else KEY_OFFSET
        if reach >= limit - 1:
            raise ValueError(f"PerceptionConfig.voxel_m = {self.voxel_m} is too small for "
                             f"max_distance_m = {config.max_distance_m}: the {config.backend} backend "
                             f"holds at most {limit} voxels either side of the ego")
        if config.backend == "octomap":
            require_pyoctomap()

    def filter(self, points_ego: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of eqs. 3-5."""
        return filter_points(points_ego, self.config)

    def occupied_centres(self, points_filtered: np.ndarray) -> np.ndarray:
        """(M, 3) centres of the occupied voxels of already filtered points, by the backend."""
        pts = np.asarray(points_filtered, dtype=np.float64).reshape(-1, 3)
        if self.config.backend == "octomap":
            return occupied_leaf_centres(build_octree(pts, self.voxel_m))
        return occupied_voxel_centres(pts, self.voxel_m)

    def occupancy_with_octree(self, points_ego: np.ndarray):
        """(``occupancy(points_ego)``, the OcTree it was read from): the tree is what
        ``AugmentedMemory.push(tree=)`` rings. Octomap backend only (``ValueError`` with the voxel
        backend, which builds no tree)."""
        if self.config.backend != "octomap":
            raise ValueError("Perception.occupancy_with_octree: the voxel backend builds no tree; "
                             "use PerceptionConfig(backend='octomap')")
        pts = _points(points_ego)
        tree = build_octree(pts[self.filter(pts)], self.voxel_m)
        return rasterise_points(occupied_leaf_centres(tree)[:, :2], self.grid), tree

    def occupancy(self, points_ego: np.ndarray) -> np.ndarray:
        """(H, W) uint8 in {0, 1}: cells holding an occupied voxel of the filtered cloud."""
        pts = _points(points_ego)
        centres = self.occupied_centres(pts[self.filter(pts)])
        return rasterise_points(centres[:, :2], self.grid)

    def occupancy_layers(self, points_ego: np.ndarray, point_body_ids: np.ndarray,
                         moving_body_ids) -> tuple[np.ndarray, np.ndarray]:
        """(occupancy (H, W) uint8, moving (H, W) uint8).

        moving: cells holding at least one filtered hit on a body in ``moving_body_ids`` (e.g.
        the PyBullet ids of the other vehicles; ``LidarScan.point_body_ids`` gives the bodies).
        Each hit is placed by the centre of its voxel, as in the occupancy, so moving <=
        occupancy cell by cell.
        """
        pts = _points(points_ego)
        ids = np.asarray(point_body_ids).reshape(-1)
        if len(ids) != len(pts):
            raise ValueError(f"point_body_ids has {len(ids)} entries for {len(pts)} points")
        keep = self.filter(pts)
        kept = pts[keep]
        occ = rasterise_points(self.occupied_centres(kept)[:, :2], self.grid)
        moving_ids = np.asarray(list(moving_body_ids) if not isinstance(moving_body_ids, np.ndarray)
                                else moving_body_ids).reshape(-1)
        on_moving = np.isin(ids[keep], moving_ids)
        centres = voxel_centres(voxel_keys(kept[on_moving], self.voxel_m), self.voxel_m)
        return occ, rasterise_points(centres[:, :2], self.grid)


def _points(points_ego: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_ego, dtype=np.float64)
    if pts.size == 0:
        return pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_ego must have shape (N, 3), got {pts.shape}")
    return pts


__all__ = ["EGO_ROOF_HEIGHT_M", "GridSpec", "Perception", "PerceptionConfig", "ego_to_world",
           "filter_points", "rasterise_footprints", "rasterise_points", "rasterise_route",
           "sensor_to_ego", "warp_grid", "warp_grids", "world_to_ego"]
