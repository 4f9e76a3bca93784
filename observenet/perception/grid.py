"""The top-view, ego-centred occupancy grid: cell <-> metre conversions, frame changes and
rasterisation of known geometry (points, routes, vehicle footprints).

Ego frame: origin at the rear axle on the ground, +x forward, +y left, z up.
Image convention: row 0 is the front edge (+x max), column 0 the left edge (+y max).
Pixel coordinates as OpenCV uses them: ``u`` (column, along -y) and ``v`` (row, along -x), cell
centres at integer ``(u, v)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# cv2 drawing takes int32 pixel coordinates; farther points are clipped to this many pixels
# (at 0.8 m per cell: 838 km), far beyond any grid, so clipping never changes what is drawn
# inside one except for polylines between two such points.
_MAX_PIXEL = 1 << 20
BOUNDARY_TOL_CELLS = 1e-9


@dataclass(frozen=True)
class GridSpec:
    """Top-view ego-centred occupancy grid. Ego frame: origin at the rear axle on the ground,
    +x forward, +y left. Image convention: row 0 is the front edge (+x max), column 0 the left
    edge (+y max); cell (r, c) covers x in [x_max - (r+1)*res, x_max - r*res), y likewise.

    With the defaults (102.4 m, 0.8 m, no forward offset) the grid is 128 x 128 cells, x and y
    span [-51.2, 51.2) m and the ego origin lies on the corner shared by cells 63 and 64 in each
    direction; ``xy_to_cell`` puts it in cell (63, 63).
    """

    size_m: float = 102.4  # side of the square grid
    resolution_m: float = 0.8  # -> 128 x 128 cells
    forward_offset_m: float = 0.0  # grid centre this far ahead of the rear axle (0: ego-centred)

    def __post_init__(self) -> None:
        for name in ("size_m", "resolution_m", "forward_offset_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
                raise ValueError(f"GridSpec.{name} must be a finite number, got {value!r}")
        if not self.resolution_m > 0:
            raise ValueError(f"GridSpec.resolution_m must be > 0, got {self.resolution_m}")
        if not self.size_m > 0:
            raise ValueError(f"GridSpec.size_m must be > 0, got {self.size_m}")
        n = self.size_m / self.resolution_m
        if abs(n - round(n)) > 1e-6 * max(1.0, n) or round(n) < 1:
            raise ValueError(f"GridSpec.size_m / GridSpec.resolution_m must be an integer >= 1 "
                             f"(the number of cells), got {self.size_m} / {self.resolution_m} = {n:g}")

    # -- geometry ---------------------------------------------------------------------------
    @property
    def cells(self) -> int:
        """Cells along each side (the grid is ``cells x cells``)."""
        return int(round(self.size_m / self.resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.cells, self.cells)

    @property
    def x_max_m(self) -> float:
        """Front edge of the grid, ego frame."""
        return self.forward_offset_m + self.size_m / 2

    @property
    def y_max_m(self) -> float:
        """Left edge of the grid, ego frame."""
        return self.size_m / 2

    def xy_to_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) ego-frame metres -> (rows, cols), int64, possibly out of range (see ``inside``).

        Half-open cells as in the class docstring: ``x = x_max - r * res`` lies in row ``r - 1``.
        A point less than ``BOUNDARY_TOL_CELLS`` (1e-9 of a cell) short of a boundary counts
        as on it, so float noise of frame changes (a route through the ego origin, which is a
        cell corner on the default grid) does not flip points between two cells.
        Non-finite inputs give out-of-range indices.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        res = self.resolution_m
        with np.errstate(invalid="ignore", over="ignore"):
            fr = np.floor((xy[:, 0] - self.x_max_m) / res + BOUNDARY_TOL_CELLS)
            fc = np.floor((xy[:, 1] - self.y_max_m) / res + BOUNDARY_TOL_CELLS)
        # -1 - floor(...) == ceil((x_max - x) / res) - 1; clip so that int conversion is defined.
        big = float(_MAX_PIXEL)
        rows = (-1.0 - np.clip(np.nan_to_num(fr, nan=big), -big, big)).astype(np.int64)
        cols = (-1.0 - np.clip(np.nan_to_num(fc, nan=big), -big, big)).astype(np.int64)
        return rows, cols

    def cell_to_xy(self, rows, cols) -> np.ndarray:
        """Cell centres, (N, 2) ego-frame metres."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1)
        cols = np.asarray(cols, dtype=np.float64).reshape(-1)
        res = self.resolution_m
        return np.stack([self.x_max_m - (rows + 0.5) * res, self.y_max_m - (cols + 0.5) * res], -1)

    def inside(self, rows, cols) -> np.ndarray:
        """Boolean mask of the cells that lie in the grid."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        n = self.cells
        return (rows >= 0) & (rows < n) & (cols >= 0) & (cols < n)

    # -- pixel coordinates (OpenCV) ---------------------------------------------------------
    def ego_to_pixel(self) -> np.ndarray:
        """3x3 homogeneous map from ego-frame metres (x, y, 1) to continuous pixel (u, v, 1),
        cell centres at integer (u, v)."""
        s = 1.0 / self.resolution_m
        return np.array([[0.0, -s, self.y_max_m * s - 0.5],
                         [-s, 0.0, self.x_max_m * s - 0.5],
                         [0.0, 0.0, 1.0]])

    def pixel_to_ego(self) -> np.ndarray:
        """Inverse of ``ego_to_pixel``."""
        r = self.resolution_m
        return np.array([[0.0, -r, self.x_max_m - 0.5 * r],
                         [-r, 0.0, self.y_max_m - 0.5 * r],
                         [0.0, 0.0, 1.0]])


# -- frames -------------------------------------------------------------------------------------
def pose_matrix(pose) -> np.ndarray:
    """3x3 homogeneous ego -> world transform of a pose (x, y, phi)."""
    x, y, phi = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(-1)[:3])
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _check_pose(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"a pose must be three finite numbers (x_m, y_m, phi_rad), got {pose}")
    return pose


def world_to_ego(xy_world: np.ndarray, pose) -> np.ndarray:
    """(N, 2) world xy -> (N, 2) xy in the ego frame of ``pose = (x, y, phi)``."""
    x, y, phi = _check_pose(pose)
    d = np.asarray(xy_world, dtype=np.float64).reshape(-1, 2) - (x, y)
    c, s = math.cos(phi), math.sin(phi)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def ego_to_world(xy_ego: np.ndarray, pose) -> np.ndarray:
    """(N, 2) xy in the ego frame of ``pose`` -> (N, 2) world xy."""
    x, y, phi = _check_pose(pose)
    p = np.asarray(xy_ego, dtype=np.float64).reshape(-1, 2)
    c, s = math.cos(phi), math.sin(phi)
    return np.stack([c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y], -1)


# -- rasterisation ------------------------------------------------------------------------------
def rasterise_points(xy_ego: np.ndarray, spec: GridSpec) -> np.ndarray:
    """(H, W) uint8 grid with 1 in every cell holding at least one of the (N, 2) ego-frame points;
    points outside the grid are dropped."""
    n = spec.cells
    rows, cols = spec.xy_to_cell(xy_ego)
    keep = spec.inside(rows, cols)
    flat = np.zeros(n * n, dtype=np.uint8)
    flat[rows[keep] * n + cols[keep]] = 1
    return flat.reshape(n, n)


def _cells_as_pixels(xy_ego: np.ndarray, spec: GridSpec) -> np.ndarray:
    rows, cols = spec.xy_to_cell(xy_ego)
    return np.stack([cols, rows], -1).clip(-_MAX_PIXEL, _MAX_PIXEL).astype(np.int32)


def rasterise_route(route_xy_world: np.ndarray, pose, spec: GridSpec,
                    thickness_cells: int = 1) -> np.ndarray:
    """(H, W) uint8: the route polyline ((N, 2) world xy, or a ``Route``) drawn
    (cv2.polylines, value 1) in the ego frame of ``pose``. Each vertex is snapped to its cell (``GridSpec.xy_to_cell``), so a route through
    the ego origin along its heading is drawn in the ego's column (63 on the default grid).
    thickness_cells: line width in cells (the 1-cell line dilated by a disc of that diameter;
    an even width extends one cell more to the right / rear)."""
    if int(thickness_cells) != thickness_cells or thickness_cells < 1:
        raise ValueError(f"thickness_cells must be an integer >= 1, got {thickness_cells}")
    route = np.asarray(getattr(route_xy_world, "points", route_xy_world), dtype=np.float64).reshape(-1, 2)
    out = np.zeros(spec.shape, dtype=np.uint8)
    route = route[np.all(np.isfinite(route), axis=1)]
    if len(route) == 0:
        return out
    px = _cells_as_pixels(world_to_ego(route, pose), spec)
    if len(px) == 1:
        px = np.concatenate([px, px])
    cv2.polylines(out, [px.reshape(-1, 1, 2)], False, 1, 1, cv2.LINE_8)
    t = int(thickness_cells)
    if t > 1:  # cv2's own thick lines are wider than asked (thickness 3 draws 5 px)
        out = cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (t, t)))
    return out


_FILL_SHIFT = 8  # sub-pixel bits for fillPoly vertices


def rasterise_footprints(corners_world: np.ndarray, pose, spec: GridSpec) -> np.ndarray:
    """(H, W) uint8: the (M, 4, 2) world-frame vehicle rectangles (e.g.
    ``VehicleParams.footprint``) filled with 1 (cv2.fillPoly, sub-pixel vertices) in the ego
    frame of ``pose``: the ground-truth grid of known vehicles."""
    corners = np.asarray(corners_world, dtype=np.float64)
    if corners.size == 0:
        return np.zeros(spec.shape, dtype=np.uint8)
    if corners.ndim == 2:
        corners = corners[None]
    if corners.ndim != 3 or corners.shape[2] != 2:
        raise ValueError(f"corners_world must have shape (M, K, 2), got {corners.shape}")
    m, k = corners.shape[:2]
    ego = world_to_ego(corners.reshape(-1, 2), pose)
    uv = np.c_[ego, np.ones(len(ego))] @ spec.ego_to_pixel()[:2].T
    uv = np.clip(np.nan_to_num(uv, nan=-_MAX_PIXEL), -_MAX_PIXEL, _MAX_PIXEL)
    pts = np.round(uv * (1 << _FILL_SHIFT)).astype(np.int32).reshape(m, k, 1, 2)
    out = np.zeros(spec.shape, dtype=np.uint8)
    # one fillPoly per vehicle: given several polygons at once, fillPoly fills by even-odd
    # crossings, so the overlap of two footprints would come out empty
    for poly in pts:
        cv2.fillPoly(out, [poly], 1, cv2.LINE_8, _FILL_SHIFT)
    return out
