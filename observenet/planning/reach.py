"""The reachability gate: which cells an object could occupy a given time ahead, starting from
what moved over the observed frames or from outside the grid. The temporal planner counts a
predicted cell only where it is reachable (phantom cars on an empty road are not), and the pass
decision does the same for the passing lane."""

from __future__ import annotations

import cv2
import numpy as np

from ..perception.grid import GridSpec
from .dwa import free_distance_field


def reachable(free_oldest: np.ndarray, free_newest: np.ndarray, times_s: np.ndarray, speed_mps: float,
              margin_m: float, spec: GridSpec, not_sources: np.ndarray | None = None) -> np.ndarray:
    """(K, H, W) cells that an object could occupy at each of ``times_s`` (K,): within
    ``speed_mps * t + margin_m`` of a moving cell or of the grid's border.

    free_oldest, free_newest: (H, W) free masks of the oldest and newest observed frames (the
    same ego frame). Moving cells are occupied in the newest frame with no occupied cell within
    one cell of them in the oldest: lidar flicker on a wall's edge is not motion, a car that
    moved over the memory's span is. Static cells are no sources (they are OR-ed in anyway), so
    a car that stood still is gated until it has moved a cell. not_sources: (H, W) cells that
    are no sources even if they moved (the pass decision keeps only its passing lane's)."""
    res = spec.resolution_m
    occ_old = np.ascontiguousarray(~free_oldest).view(np.uint8)
    near_old = cv2.dilate(occ_old, np.ones((3, 3), np.uint8)).view(bool)
    moving = ~free_newest & ~near_old
    if not_sources is not None:
        moving &= ~not_sources
    h, w = spec.shape
    # distance (m) between cell centres to the nearest moving cell (the field measures to its
    # edge; its cap, the grid's diagonal, is beyond the border's distance below), and to the
    # border (objects entering the grid)
    d = free_distance_field(~moving, spec) + np.float32(res / 2)
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
    d_border = np.minimum(np.minimum(rows, h - 1 - rows), np.minimum(cols, w - 1 - cols)) * res
    d = np.minimum(d, d_border.astype(np.float32))
    reach = speed_mps * np.asarray(times_s, np.float64).reshape(-1) + margin_m
    return d[None] <= reach[:, None, None].astype(np.float32)
