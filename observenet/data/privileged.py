"""The privileged bird's-eye view: what Learning by Cheating's teacher sees.

The teacher of LBC (Chen et al., CoRL 2019) cheats: it sees the ground truth, not the sensor.
Here that is the dataset's privileged layer (format 2, ``observenet/data/format.py``): every
other vehicle's state at each sample, the shared body rectangle and the episode's road outlines.
``privileged_bev`` draws them on the ObserveNet grid in the ego frame at the window's anchor:

    road            the paved surface of every road of the layout
    route           the reference route (the same raster as ObserveNet's route input)
    vehicles        every other vehicle's full footprint now, occluded or not
    vehicles_-0.5s  the same 0.5 s earlier, and 1.0 s earlier: so that speed is visible
    vehicles_-1.0s

ObserveNet never reads this layer (``WindowDataset(with_privileged=False)``, the default).
"""

from __future__ import annotations

import numpy as np

from ..dynamics import VehicleLimits
from ..perception import GridSpec, rasterise_route, world_to_ego

PRIVILEGED_CHANNELS = ("road", "route", "vehicles", "vehicles_-0.5s", "vehicles_-1.0s")
VEHICLE_FRAMES_BACK = (0, 1, 2)  # the vehicles channels: frames (of frame_dt_s) before the anchor


def shard_body(meta: dict) -> VehicleLimits:
    """The body rectangle of a format-2 shard's vehicles (its ``agent_body``)."""
    return VehicleLimits(**meta["agent_body"])


def box_corners(states: np.ndarray, body: VehicleLimits) -> np.ndarray:
    """(..., 4) states ``[x, y, v, phi]`` -> (..., 4, 2) corners of ``body``'s rectangle
    (``length_m``, ``width_m``, ``centre_offset_m``) in the same frame, counter-clockwise (as
    ``VehicleParams.footprint``)."""
    hl, hw = body.length_m / 2, body.width_m / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]) + [body.centre_offset_m, 0.0]  # (4, 2)
    c, s = np.cos(states[..., 3])[..., None], np.sin(states[..., 3])[..., None]
    x = states[..., 0:1] + c * local[:, 0] - s * local[:, 1]
    y = states[..., 1:2] + s * local[:, 0] + c * local[:, 1]
    return np.stack([x, y], -1)


def cell_centres(spec: GridSpec) -> np.ndarray:
    """(H, W, 2) ego-frame xy of every cell centre."""
    rows, cols = np.mgrid[0:spec.cells, 0:spec.cells]
    uv1 = np.stack([cols, rows, np.ones_like(rows)], -1).astype(np.float64)
    return (uv1 @ spec.pixel_to_ego().T)[..., :2]


def fill_convex(polygons: np.ndarray, spec: GridSpec) -> np.ndarray:
    """(H, W) bool: the cells whose centre lies inside any of the (P, K, 2) ego-frame convex
    polygons (either winding); polygons with a NaN vertex are left out."""
    polygons = np.asarray(polygons, np.float64).reshape(-1, *np.shape(polygons)[-2:])
    polygons = polygons[np.all(np.isfinite(polygons), axis=(1, 2))]
    if len(polygons) == 0:
        return np.zeros(spec.shape, bool)
    p = cell_centres(spec).reshape(1, 1, -1, 2)  # (1, 1, C, 2)
    a = polygons[:, :, None, :]  # (P, K, 1, 2)
    edge = np.roll(polygons, -1, axis=1)[:, :, None, :] - a
    cross = edge[..., 0] * (p[..., 1] - a[..., 1]) - edge[..., 1] * (p[..., 0] - a[..., 0])  # (P, K, C)
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)  # (P, C)
    return inside.any(0).reshape(spec.shape)


def privileged_bev(agents: np.ndarray, body: VehicleLimits, roads: np.ndarray, route_xy: np.ndarray, pose,
                   spec: GridSpec) -> np.ndarray:
    """(5, H, W) uint8, the channels of ``PRIVILEGED_CHANNELS`` in the ego frame of ``pose``
    (x, y, phi). ``agents`` (3, M, 4): the other vehicles' world-frame ``[x, y, v, phi]`` now,
    0.5 s and 1.0 s earlier (NaN rows: no vehicle); ``roads`` (R, 4, 2) world-frame outlines;
    ``route_xy`` (P, 2) the world-frame reference route."""
    roads = np.asarray(roads, np.float64).reshape(-1, 4, 2)
    road = fill_convex(world_to_ego(roads.reshape(-1, 2), pose).reshape(roads.shape), spec) if len(roads) \
        else np.zeros(spec.shape, bool)
    layers = [road, rasterise_route(route_xy, pose, spec) > 0]
    for frame in np.asarray(agents, np.float64):
        corners = box_corners(frame, body)  # (M, 4, 2) world
        ego = world_to_ego(np.nan_to_num(corners.reshape(-1, 2), nan=1e9), pose).reshape(corners.shape)
        ego[~np.isfinite(corners)] = np.nan
        layers.append(fill_convex(ego, spec))
    return np.stack(layers).astype(np.uint8)


__all__ = ["PRIVILEGED_CHANNELS", "VEHICLE_FRAMES_BACK", "box_corners", "cell_centres", "fill_convex",
           "privileged_bev", "shard_body"]
