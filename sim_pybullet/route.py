"""Polylines with arc length, interpolation, projection and curvature.

``Polyline`` is the one polyline type: the world's routes (``Route``) and the planner's
reference paths (``observenet.planning.dwa.ReferencePath``) are polylines with their own
construction rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def resample(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """The polyline (M >= 2, 2) resampled at equal arc-length steps of about ``spacing_m``,
    both ends kept: (n, 2), n >= 2."""
    pts = np.asarray(points, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    s_new = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(s_new, s, pts[:, 0]), np.interp(s_new, s, pts[:, 1])], 1)


@dataclass(frozen=True)
class Projection:
    """Where a point lies relative to a polyline."""

    s_m: float  # arc length of the closest point
    lateral_m: float  # signed distance, positive to the left of the polyline's direction
    heading_rad: float  # heading of the closest point's segment
    curvature_1pm: float  # curvature at s, positive turning left


@dataclass(frozen=True, eq=False)
class Polyline:
    """A 2D polyline parametrised by its arc length.

    points: (N, 2) xy in metres, N >= 1. ``s`` (N,) is the arc length at each point,
    ``segments`` (N - 1, 2) and ``segment_lengths`` (N - 1,) the vectors between consecutive
    points and their lengths. Queries by arc length hold the end points beyond the ends
    (``pose`` extrapolates instead).
    """

    points: np.ndarray
    s: np.ndarray = field(init=False, repr=False)
    segments: np.ndarray = field(init=False, repr=False)
    segment_lengths: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 1:
            raise ValueError(f"{type(self).__name__} points must have shape (N>=1, 2), got {pts.shape}")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "segments", seg)
        object.__setattr__(self, "segment_lengths", seg_len)
        object.__setattr__(self, "s", np.concatenate([[0.0], np.cumsum(seg_len)]))

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @cached_property
    def heading(self) -> np.ndarray:
        """(N,) heading of the segment from each point (the last point repeats the last
        segment's; 0 for a single point), in [-pi, pi]."""
        if len(self.segments) == 0:
            return np.zeros(1)
        heading = np.arctan2(self.segments[:, 1], self.segments[:, 0])
        return np.concatenate([heading, heading[-1:]])

    @cached_property
    def heading_unwrapped(self) -> np.ndarray:
        """``heading`` without 2 pi jumps (what interpolation along the polyline needs)."""
        return np.unwrap(self.heading)

    @cached_property
    def curvature(self) -> np.ndarray:
        """(N,) curvature (1/m, positive turning left): the turning angle per length at each
        point, averaged over ~3 m because per vertex it is noisy."""
        if len(self.segments) == 0:
            return np.zeros(1)
        dh = np.diff(self.heading_unwrapped)
        ds = np.maximum(np.diff(self.s), 1e-9)
        kappa = np.concatenate([dh / ds, [0.0]])
        k = max(1, int(round(3.0 / max(np.median(ds), 1e-3))))
        if k > 1 and len(kappa) > k:
            kappa = np.convolve(kappa, np.ones(k) / k, mode="same")
        return kappa

    def point_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """xy at arc length(s), shape (..., 2); clamps to the ends."""
        return np.stack([np.interp(s_m, self.s, self.points[:, 0]),
                         np.interp(s_m, self.s, self.points[:, 1])], -1)

    def heading_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """Unwrapped heading at arc length(s), linearly interpolated; clamps to the ends."""
        return np.interp(s_m, self.s, self.heading_unwrapped)

    def pose(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at arc lengths ``s_m``, extended straight beyond both ends."""
        sc = np.clip(s_m, 0.0, self.length_m)
        h = np.interp(sc, self.s, self.heading_unwrapped)
        extra = s_m - sc
        x = np.interp(sc, self.s, self.points[:, 0]) + extra * np.cos(h)
        y = np.interp(sc, self.s, self.points[:, 1]) + extra * np.sin(h)
        return x, y, h

    def _closest(self, xy: np.ndarray, first: int = 0,
                 stop: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points xy (B, 2) (the polyline has a segment): each one's closest segment i (B,)
        among segments ``first:stop``, the fraction t (B,) along it and the closest point (B, 2),
        over those segments at once."""
        a = self.points[:-1][first:stop]
        ab = self.segments[first:stop]
        t = np.clip(np.einsum("bij,ij->bi", xy[:, None, :] - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        closest = a + t[..., None] * ab  # (B, M, 2)
        d2 = np.sum((closest - xy[:, None, :]) ** 2, axis=2)
        i = np.argmin(d2, axis=1)
        rows = np.arange(len(xy))
        return i + first, t[rows, i], closest[rows, i]

    def project(self, xy: np.ndarray) -> Projection:
        """Closest point to ``xy`` (2,), searched over all segments at once."""
        xy = np.asarray(xy, dtype=float).reshape(2)
        if len(self.segments) == 0:  # one point: no direction, no side
            return Projection(0.0, float(np.hypot(*(xy - self.points[0]))), 0.0, 0.0)
        return self._projection(xy, *(x[0] for x in self._closest(xy[None])))

    def project_near(self, xy: np.ndarray, s_m: float, behind_m: float = 5.0,
                     ahead_m: float = 20.0) -> Projection:
        """Closest point to ``xy`` (2,) among the segments within ``[s_m - behind_m, s_m +
        ahead_m]`` of arc length: the projection of something that tracks its progress along a
        polyline that passes the same place twice (a loop, a crossing), where the global
        closest point may belong to the other pass."""
        xy = np.asarray(xy, dtype=float).reshape(2)
        if len(self.segments) == 0:
            return self.project(xy)
        first = min(len(self.segments) - 1, max(0, int(np.searchsorted(self.s, s_m - behind_m, side="right")) - 1))
        stop = min(len(self.segments), max(first + 1, int(np.searchsorted(self.s, s_m + ahead_m, side="left"))))
        return self._projection(xy, *(x[0] for x in self._closest(xy[None], first, stop)))

    def _projection(self, xy: np.ndarray, i: int, t: float, closest: np.ndarray) -> Projection:
        s = self.s[i] + t * (self.s[i + 1] - self.s[i])
        h = self.heading[i]
        rel = xy - closest
        lateral = -np.sin(h) * rel[0] + np.cos(h) * rel[1]
        return Projection(float(s), float(lateral), float(h), float(np.interp(s, self.s, self.curvature)))

    def arc_lengths(self, xy: np.ndarray) -> np.ndarray:
        """Arc length (B,) of the closest point to each of xy (B, 2): ``project(p).s_m`` for
        every point in one pass."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if len(self.segments) == 0:
            return np.zeros(len(xy))
        i, t, _ = self._closest(xy)
        return self.s[i] + t * (self.s[i + 1] - self.s[i])

    def signed_distances(self, xy: np.ndarray) -> np.ndarray:
        """Signed distance of many points (T, 2) to the polyline, positive left, (T,)."""
        if len(self.segments) == 0:
            return np.hypot(xy[:, 0] - self.points[0, 0], xy[:, 1] - self.points[0, 1])
        a = self.points[:-1][None]  # (1, S, 2)
        ab = self.segments[None]
        rel = xy[:, None, :] - a  # (T, S, 2)
        t = np.clip(np.sum(rel * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        d = rel - t[..., None] * ab
        d2 = np.sum(d * d, -1)
        i = np.argmin(d2, axis=1)
        rows = np.arange(len(xy))
        cross = ab[0, i, 0] * rel[rows, i, 1] - ab[0, i, 1] * rel[rows, i, 0]
        return np.sign(cross) * np.sqrt(d2[rows, i])


@dataclass(frozen=True)
class Route(Polyline):
    """A route of the world: a polyline densely resampled so that per-segment geometry is
    smooth. points: (N, 2) world xy in metres, N >= 2, consecutive points distinct."""

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"Route points must have shape (N>=2, 2), got {pts.shape}")
        super().__post_init__()
        if np.any(self.segment_lengths <= 1e-9):
            raise ValueError("Route points must be distinct consecutive points")

    @classmethod
    def from_waypoints(cls, waypoints: np.ndarray, spacing_m: float = 0.5) -> "Route":
        """Resample a coarse polyline (M, 2) at about ``spacing_m``."""
        return cls(resample(waypoints, spacing_m))

    @classmethod
    def from_function(cls, s_m: np.ndarray, lateral_m: np.ndarray, origin: tuple[float, float],
                      heading_rad: float) -> "Route":
        """A route along a straight line from ``origin`` with ``heading_rad``, displaced
        laterally (to the left) by ``lateral_m[i]`` at distance ``s_m[i]``."""
        c, s = np.cos(heading_rad), np.sin(heading_rad)
        x = origin[0] + s_m * c - lateral_m * s
        y = origin[1] + s_m * s + lateral_m * c
        return cls(np.stack([x, y], 1))


class PolylineBundle:
    """K polylines evaluated together, one arc length (or a row of them) per polyline, with
    one ``np.interp`` for all: the polylines are laid end to end on one arc-length axis, each
    shifted past the previous one's end, and queries are clamped to their own polyline.

    lengths_m: (K,) each polyline's length.
    """

    def __init__(self, polylines: list[Polyline]):
        if not polylines:
            raise ValueError("PolylineBundle needs at least one polyline")
        self.lengths_m = np.array([pl.length_m for pl in polylines])
        self.offsets_m = np.concatenate([[0.0], np.cumsum(self.lengths_m[:-1] + 1.0)])  # 1 m apart
        self._s = np.concatenate([pl.s + o for pl, o in zip(polylines, self.offsets_m)])
        self._xy = np.concatenate([pl.points for pl in polylines])
        self._heading = np.concatenate([pl.heading_unwrapped for pl in polylines])

    def _global(self, s_m: np.ndarray) -> np.ndarray:
        s_m = np.asarray(s_m, dtype=float)
        shape = (len(self.lengths_m),) + (1,) * (s_m.ndim - 1)
        return self.offsets_m.reshape(shape) + np.clip(s_m, 0.0, self.lengths_m.reshape(shape))

    def point_at(self, s_m: np.ndarray) -> np.ndarray:
        """s_m (K, ...) -> (K, ..., 2) points, each on its own polyline (clamped to its ends)."""
        g = self._global(s_m)
        return np.stack([np.interp(g, self._s, self._xy[:, 0]), np.interp(g, self._s, self._xy[:, 1])], -1)

    def heading_at(self, s_m: np.ndarray) -> np.ndarray:
        """s_m (K, ...) -> (K, ...) unwrapped headings, linearly interpolated."""
        return np.interp(self._global(s_m), self._s, self._heading)
