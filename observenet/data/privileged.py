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
from ..perception import GridSpec, rasterise_footprints, rasterise_route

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


def privileged_bev(agents: np.ndarray, body: VehicleLimits, roads: np.ndarray, route_xy: np.ndarray, pose,
                   spec: GridSpec) -> np.ndarray:
    """(5, H, W) uint8, the channels of ``PRIVILEGED_CHANNELS`` in the ego frame of ``pose``
    (x, y, phi). ``agents`` (3, M, 4): the other vehicles' world-frame ``[x, y, v, phi]`` now,
    0.5 s and 1.0 s earlier (NaN rows: no vehicle); ``roads`` (R, 4, 2) world-frame outlines;
    ``route_xy`` (P, 2) the world-frame reference route."""
    roads = np.asarray(roads, np.float64).reshape(-1, 4, 2)
    layers = [rasterise_footprints(roads, pose, spec), rasterise_route(route_xy, pose, spec)]
    for frame in np.asarray(agents, np.float64):
        present = np.all(np.isfinite(frame), axis=1)  # NaN rows: no vehicle
        layers.append(rasterise_footprints(box_corners(frame[present], body), pose, spec))
    return (np.stack(layers) > 0).astype(np.uint8)


__all__ = ["PRIVILEGED_CHANNELS", "VEHICLE_FRAMES_BACK", "box_corners", "privileged_bev", "shard_body"]
