"""Reference routes: 2D polylines with arc length, projection and curvature."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Projection:
    """Where a point lies relative to a route."""

    s_m: float  # arc length of the closest point
    lateral_m: float  # signed distance, positive to the left of the route direction
    heading_rad: float  # route heading at s
    curvature_1pm: float  # route curvature at s, positive turning left


@dataclass(frozen=True)
class Route:
    """A polyline route, densely resampled so that per-segment geometry is smooth.

    points: (N, 2) world xy in metres, N >= 2, consecutive points distinct.
    """

    points: np.ndarray
    s: np.ndarray = field(init=False, repr=False)  # (N,) arc length at each point
    heading: np.ndarray = field(init=False, repr=False)  # (N,) heading of the segment from i
    curvature: np.ndarray = field(init=False, repr=False)  # (N,)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"Route points must have shape (N>=2, 2), got {pts.shape}")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(seg_len <= 1e-9):
            raise ValueError("Route points must be distinct consecutive points")
        s = np.concatenate([[0.0], np.cumsum(seg_len)])
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        heading = np.concatenate([heading, heading[-1:]])
        dh = np.diff(np.unwrap(heading))
        ds = np.maximum(np.diff(s), 1e-9)
        kappa = np.concatenate([dh / ds, [0.0]])
        # Curvature from turning angle per length is noisy per vertex: smooth over ~3 m.
        k = max(1, int(round(3.0 / max(np.median(ds), 1e-3))))
        if k > 1 and len(kappa) > k:
            kappa = np.convolve(kappa, np.ones(k) / k, mode="same")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "heading", heading)
        object.__setattr__(self, "curvature", kappa)

    @classmethod
    def from_waypoints(cls, waypoints: np.ndarray, spacing_m: float = 0.5) -> "Route":
        """Resample a coarse polyline (M, 2) at about ``spacing_m``."""
        wp = np.asarray(waypoints, dtype=float)
        seg_len = np.hypot(*np.diff(wp, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg_len)])
        n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
        s_new = np.linspace(0.0, s[-1], n)
        return cls(np.stack([np.interp(s_new, s, wp[:, 0]), np.interp(s_new, s, wp[:, 1])], 1))

    @classmethod
    def from_function(cls, s_m: np.ndarray, lateral_m: np.ndarray, origin: tuple[float, float],
                      heading_rad: float) -> "Route":
        """A route along a straight line from ``origin`` with ``heading_rad``, displaced
        laterally (to the left) by ``lateral_m[i]`` at distance ``s_m[i]``."""
        c, s = np.cos(heading_rad), np.sin(heading_rad)
        x = origin[0] + s_m * c - lateral_m * s
        y = origin[1] + s_m * s + lateral_m * c
        return cls(np.stack([x, y], 1))

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def point_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """xy at arc length(s), shape (..., 2); clamps to the ends."""
        s_m = np.clip(s_m, 0.0, self.length_m)
        return np.stack([np.interp(s_m, self.s, self.points[:, 0]),
                         np.interp(s_m, self.s, self.points[:, 1])], -1)

    def heading_at(self, s_m: np.ndarray | float) -> np.ndarray:
        return np.interp(np.clip(s_m, 0.0, self.length_m), self.s, np.unwrap(self.heading))

    def project(self, xy: np.ndarray) -> Projection:
        """Closest point on the route to ``xy`` (2,), searched over all segments at once."""
        a = self.points[:-1]
        ab = np.diff(self.points, axis=0)
        t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        closest = a + t[:, None] * ab
        d2 = np.sum((closest - xy) ** 2, axis=1)
        i = int(np.argmin(d2))
        s = self.s[i] + t[i] * (self.s[i + 1] - self.s[i])
        h = self.heading[i]
        rel = xy - closest[i]
        lateral = -np.sin(h) * rel[0] + np.cos(h) * rel[1]
        return Projection(float(s), float(lateral), float(h), float(np.interp(s, self.s, self.curvature)))

    def signed_distances(self, xy: np.ndarray) -> np.ndarray:
        """Signed lateral distance of many points (T, 2) to the route, positive left, (T,)."""
        a = self.points[:-1][None]  # (1, S, 2)
        ab = np.diff(self.points, axis=0)[None]
        rel = xy[:, None, :] - a  # (T, S, 2)
        t = np.clip(np.sum(rel * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        d = rel - t[..., None] * ab
        d2 = np.sum(d * d, -1)
        i = np.argmin(d2, axis=1)
        rows = np.arange(len(xy))
        cross = ab[0, i, 0] * rel[rows, i, 1] - ab[0, i, 1] * rel[rows, i, 0]
        return np.sign(cross) * np.sqrt(d2[rows, i])
