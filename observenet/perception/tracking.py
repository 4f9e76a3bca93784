"""Object tracking on the lidar grid, and constant-velocity extrapolation of the tracked objects.

The dense flow between two grids (``perception.motion``) loses a car closing at 20 m/s: its face
moves 12.5 cells between frames 0.5 s apart, and 3-4 cells of a face one cell deep give no
reliable flow (docs/experiments/2026-12-21-short-gap-in-the-closed-loop.md). A tracker instead
works at the control tick (0.1 s, a car moves 2 m) and on objects, not cells:

1. The occupied cells of the newest grid are grouped into objects: connected components of the
   grid dilated by one cell, so that a car's outline broken by a missing ray stays one object.
   A group longer than ``max_extent_m`` is layout (a kerb, a wall) and stays where it is.
2. Each object's centroid, in the world frame, is matched to the tracks' predicted positions
   (greedy nearest neighbour within ``gate_m``). A matched object is measured by its cells within
   ``measure_radius_m`` of the track's prediction: a car whose cells touch a roadside object's
   would otherwise jump to their joint centroid, and its velocity with it. Unmatched objects
   start tracks; a track unseen for ``max_missed`` ticks ends.
3. A constant-velocity Kalman filter per track (state ``[x, y, vx, vy]``, white-acceleration
   process noise ``accel_sigma_mps2``, centroid noise ``centroid_sigma_m``) gives its velocity.
4. Every object whose track has ``min_updates`` updates and a speed of at least
   ``moving_speed_mps`` is carried ``j * frame_dt_s`` along its velocity for ``j = 1..K``; its
   cells are first swept along the velocity, away from the ego, to ``body_length_m``, since the lidar sees the
   side that faces the ego and the body lies beyond it. The other cells stay where they are, as in the flow's
   extrapolation.

The grids are in the ego frame of the newest frame, so a static world stays in place.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .grid import GridSpec, ego_to_world, world_to_ego


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's settings (SI units)."""

    # The farthest a centroid may lie from a track's prediction and still match it: a new track
    # (no velocity yet) of a car at 25 m/s, one tick on.
    gate_m: float = 2.5
    max_extent_m: float = 8.0  # a group of cells whose box diagonal is longer is layout, not a vehicle
    max_missed: int = 3  # ticks a track is carried unseen before it ends
    min_updates: int = 3  # a track moves its cells only after this many matches
    moving_speed_mps: float = 1.0  # below this a track's cells stay where they are
    accel_sigma_mps2: float = 3.0  # the process noise: the acceleration a track may have
    centroid_sigma_m: float = 0.4  # the measurement noise of a group's centroid
    # > 0: a matched group is measured by its cells within this of the track's predicted position,
    # so that a car whose cells touch a roadside object's does not jump to their joint centroid
    measure_radius_m: float = 2.0
    initial_speed_sigma_mps: float = 15.0  # a new track's velocity prior (any car's speed)
    body_length_m: float = 4.5  # how far behind its seen cells a moving object's body reaches

    def __post_init__(self) -> None:
        for name in ("gate_m", "max_extent_m", "accel_sigma_mps2", "centroid_sigma_m", "initial_speed_sigma_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackerConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_missed", "min_updates"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"TrackerConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("moving_speed_mps", "body_length_m", "measure_radius_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrackerConfig.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Track:
    """One tracked object: the filter's mean ``[x, y, vx, vy]`` (world frame, m and m/s) and its
    (4, 4) covariance at ``t_s``, its matches so far and the ticks since the last one."""

    mean: np.ndarray
    cov: np.ndarray
    t_s: float
    updates: int = 1
    missed: int = 0

    @property
    def speed_mps(self) -> float:
        return float(np.hypot(self.mean[2], self.mean[3]))


@dataclass(frozen=True)
class Objects:
    """The groups of one grid: ``labels`` (N,) the group of each occupied cell (``rows``,
    ``cols``; -1: a static cell, in no group), ``xy`` (N, 2) the cells' centres and
    ``centroids`` (M, 2) the groups', in the ego frame (m), ``extent_m`` (M,) box diagonals."""

    rows: np.ndarray
    cols: np.ndarray
    labels: np.ndarray
    xy: np.ndarray
    centroids: np.ndarray
    extent_m: np.ndarray


def find_objects(grid: np.ndarray, spec: GridSpec, before: np.ndarray | None = None) -> Objects:
    """(H, W) occupancy -> the groups of its occupied cells (connected after a one-cell dilation).
    ``before``: (H, W), an earlier frame (0.5 s) warped into this one's ego frame; a cell occupied
    within a cell of an occupied cell there is static and in no group, so that a car passing a
    kerb or a wall is not grouped with it."""
    occupied = (np.asarray(grid) > 0.5).astype(np.uint8)
    rows, cols = np.nonzero(occupied)
    kernel = np.ones((3, 3), np.uint8)
    static = (np.zeros_like(occupied, bool) if before is None
              else cv2.dilate((np.asarray(before) > 0.5).astype(np.uint8), kernel).astype(bool))
    candidate = occupied & ~static
    n, labels = cv2.connectedComponents(cv2.dilate(candidate.astype(np.uint8), kernel), connectivity=8)
    lab = np.where(static[rows, cols], -1, labels[rows, cols] - 1)  # background is 0
    m = n - 1
    xy_all = spec.cell_to_xy(rows, cols)
    if not len(rows) or m == 0:
        return Objects(rows, cols, np.full(len(rows), -1), xy_all, np.zeros((0, 2)), np.zeros(0))
    grouped = lab >= 0
    xy, lab_all, lab = xy_all[grouped], lab, lab[grouped]
    count = np.bincount(lab, minlength=m)
    centroids = np.stack([np.bincount(lab, xy[:, i], m) for i in range(2)], -1) / np.maximum(count, 1)[:, None]
    lo = np.full((m, 2), np.inf)
    hi = np.full((m, 2), -np.inf)
    np.minimum.at(lo, lab, xy)
    np.maximum.at(hi, lab, xy)
    extent = np.where(count > 0, np.hypot(*(hi - lo + spec.resolution_m).T), 0.0)
    return Objects(rows, cols, lab_all, xy_all, centroids, extent)


def _predict(track: Track, t_s: float, accel_sigma: float) -> Track:
    dt = t_s - track.t_s
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    g = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
    q = accel_sigma ** 2 * g @ g.T
    return Track(f @ track.mean, f @ track.cov @ f.T + q, t_s, track.updates, track.missed)


def _update(track: Track, z: np.ndarray, sigma: float) -> Track:
    h = np.zeros((2, 4))
    h[0, 0] = h[1, 1] = 1.0
    s = h @ track.cov @ h.T + sigma ** 2 * np.eye(2)
    k = track.cov @ h.T @ np.linalg.inv(s)
    mean = track.mean + k @ (z - h @ track.mean)
    cov = (np.eye(4) - k @ h) @ track.cov
    return Track(mean, cov, track.t_s, track.updates + 1, 0)


def _new_track(z: np.ndarray, t_s: float, config: TrackerConfig) -> Track:
    cov = np.diag([config.centroid_sigma_m ** 2] * 2 + [config.initial_speed_sigma_mps ** 2] * 2)
    return Track(np.array([z[0], z[1], 0.0, 0.0]), cov, t_s)


def step_tracks(tracks: tuple[Track, ...], objects: Objects, pose, t_s: float, config: TrackerConfig
                ) -> tuple[tuple[Track, ...], np.ndarray]:
    """The tracks after the grid of ``t_s`` seen from ``pose`` = (x, y, phi): (the new tracks,
    (M,) the index in them of each group's track, -1 for layout groups)."""
    vehicle = objects.extent_m <= config.max_extent_m
    z_world = ego_to_world(objects.centroids, pose) if len(objects.centroids) else np.zeros((0, 2))
    predicted = [_predict(tr, t_s, config.accel_sigma_mps2) for tr in tracks]
    match = np.full(len(z_world), -1)
    if predicted and vehicle.any():
        d = np.linalg.norm(np.stack([p.mean[:2] for p in predicted])[:, None] - z_world[None], axis=-1)  # (T, M)
        d[:, ~vehicle] = np.inf
        for flat in np.argsort(d, axis=None):  # greedy: the closest pair first
            i, j = np.unravel_index(flat, d.shape)
            if d[i, j] > config.gate_m:
                break
            if match[j] < 0 and i not in match:
                match[j] = i
    out: list[Track] = []
    index = np.full(len(z_world), -1)
    for i, tr in enumerate(predicted):
        groups = np.nonzero(match == i)[0]
        if len(groups):
            j = groups[0]
            z = z_world[j]
            if config.measure_radius_m > 0:  # the group's cells near the track only
                near = world_to_ego(tr.mean[None, :2], pose)[0]
                cells = objects.xy[objects.labels == j]
                close = np.linalg.norm(cells - near, axis=-1) <= config.measure_radius_m
                if close.any():
                    z = ego_to_world(cells[close].mean(axis=0)[None], pose)[0]
            out.append(_update(tr, z, config.centroid_sigma_m))
            index[j] = len(out) - 1
        elif tr.missed + 1 <= config.max_missed:
            out.append(Track(tr.mean, tr.cov, tr.t_s, tr.updates, tr.missed + 1))
    for j in np.nonzero((match < 0) & vehicle)[0]:
        out.append(_new_track(z_world[j], t_s, config))
        index[j] = len(out) - 1
    return tuple(out), index


def extrapolate(objects: Objects, tracks: tuple[Track, ...], index: np.ndarray, phi_rad: float,
                times_s: np.ndarray, spec: GridSpec, config: TrackerConfig) -> np.ndarray:
    """(K, H, W) uint8: the grid's cells at each of the ``times_s`` (s ahead), each moving object
    carried along its track's velocity (rotated into the ego frame by ``-phi_rad``) with its body
    completed, the rest in place.

    The lidar sees the side of a car that faces the ego, so the body is completed away from the
    ego along the velocity: each seen cell is swept back (an oncoming car) or on (a leader) by up
    to ``body_length_m`` less the length already seen along the velocity."""
    h, w = spec.shape
    k = len(times_s)
    out = np.zeros((k, h, w), np.uint8)
    if not len(objects.rows):
        return out
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    m = len(index)
    vel = np.zeros((m + 1, 2))  # (M + 1, 2) ego-frame velocity of each group, 0 where it stays; row M: static cells
    for j, t in enumerate(index):  # a handful of groups
        if t >= 0 and tracks[t].updates >= config.min_updates and tracks[t].speed_mps >= config.moving_speed_mps:
            vx, vy = tracks[t].mean[2:]
            vel[j] = [c * vx + s * vy, -s * vx + c * vy]
    speed = np.linalg.norm(vel, axis=-1)
    unit = np.divide(vel, speed[:, None], out=np.zeros_like(vel), where=speed[:, None] > 0)  # (M, 2)
    centroids = np.concatenate([objects.centroids, np.zeros((1, 2))])
    away = np.where(np.sum(unit * centroids, -1) >= 0, 1.0, -1.0)  # +1: the body lies ahead along v
    xy = objects.xy  # (N, 2)
    along = np.sum(xy * unit[objects.labels], -1)  # (N,) each cell's position along its group's velocity
    lo = np.full(m + 1, np.inf)
    hi = np.full(m + 1, -np.inf)
    np.minimum.at(lo, objects.labels, along)
    np.maximum.at(hi, objects.labels, along)
    seen = np.where(hi >= lo, hi - lo + spec.resolution_m, 0.0)  # (M + 1,) the length seen along v
    missing = np.clip(config.body_length_m - seen, 0.0, None)  # (M + 1,) the body not seen
    steps = np.append(np.arange(0.0, config.body_length_m, spec.resolution_m), config.body_length_m)  # (B,)
    cell_missing = np.where(speed[objects.labels] > 0, missing[objects.labels], 0.0)  # (N,)
    previous = np.concatenate([[-1.0], steps[:-1]])  # a step is kept while the one before it falls short
    keep = previous[:, None] < cell_missing[None] - 1e-9  # (B, N); step 0 always: the seen cell itself
    reach = np.minimum(steps[:, None], cell_missing[None])  # (B, N): the last step ends where the body does
    sweep = away[objects.labels][None, :, None] * unit[objects.labels][None] * reach[..., None]
    body = (xy[None] + sweep)[keep]  # (P, 2)
    body_v = np.broadcast_to(vel[objects.labels][None], keep.shape + (2,))[keep]  # (P, 2)
    pts = body[None] + np.asarray(times_s, np.float64)[:, None, None] * body_v[None]  # (K, P, 2)
    rows, cols = spec.xy_to_cell(pts.reshape(-1, 2))
    step = np.repeat(np.arange(k), len(body))
    inside = spec.inside(rows, cols)
    out[step[inside], rows[inside], cols[inside]] = 1
    return out


__all__ = ["Objects", "Track", "TrackerConfig", "extrapolate", "find_objects", "step_tracks"]
