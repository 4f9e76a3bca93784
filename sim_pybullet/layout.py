"""Road layouts: roads with lanes (lane centre polylines are the reference routes) and the
static scenery along them (buildings, barriers, parked cars) as boxes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .route import Route

LANE_WIDTH_M = 3.5


@dataclass(frozen=True)
class Box:
    """A static box on the ground: centre xy, size (length along yaw, width, height) in m."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float
    kind: str  # "building" | "barrier" | "parked_car"

    def corners(self) -> np.ndarray:
        """(4, 2) world corners."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        hl, hw = self.length_m / 2, self.width_m / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return np.array([self.x_m, self.y_m]) + local @ np.array([[c, s], [-s, c]])


@dataclass(frozen=True)
class Road:
    """A straight two-way road: centre line from ``start`` along ``heading_rad``.

    Lanes are ``LANE_WIDTH_M`` wide, ``lanes_per_direction`` each way; right-hand traffic, so
    the lanes in the road's direction lie to the right of the centre line.
    """

    name: str
    start_xy: tuple[float, float]
    heading_rad: float
    length_m: float
    lanes_per_direction: int = 1
    shoulder_m: float = 1.5

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_direction * LANE_WIDTH_M + self.shoulder_m

    def point(self, s_m: float | np.ndarray, lateral_m: float | np.ndarray = 0.0) -> np.ndarray:
        """World xy at distance ``s_m`` along the road and ``lateral_m`` to its left."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        s_m, lateral_m = np.broadcast_arrays(np.asarray(s_m, float), np.asarray(lateral_m, float))
        return np.stack([self.start_xy[0] + s_m * c - lateral_m * s,
                         self.start_xy[1] + s_m * s + lateral_m * c], -1)

    def lane_offset_m(self, lane: int) -> float:
        """Lateral offset of lane centre ``lane``: 0 is the rightmost lane in the road's
        direction (negative offset), -1 the first lane of the opposite direction."""
        if lane >= 0:
            return -(lane + 0.5) * LANE_WIDTH_M
        return (-lane - 0.5) * LANE_WIDTH_M

    def lane_route(self, lane: int, reverse: bool = False, s0_m: float = 0.0,
                   s1_m: float | None = None, spacing_m: float = 0.5) -> Route:
        s1_m = self.length_m if s1_m is None else s1_m
        s = np.arange(s0_m, s1_m + 1e-9, spacing_m)
        pts = self.point(s, self.lane_offset_m(lane))
        return Route(pts[::-1].copy() if reverse else pts)

    def polygon(self) -> np.ndarray:
        """(4, 2) outline of the paved surface."""
        hw = self.half_width_m
        return np.stack([self.point(0, -hw), self.point(self.length_m, -hw),
                         self.point(self.length_m, hw), self.point(0, hw)])


@dataclass
class Layout:
    """Roads and static boxes of one world."""

    roads: list[Road] = field(default_factory=list)
    boxes: list[Box] = field(default_factory=list)

    def road(self, name: str) -> Road:
        for r in self.roads:
            if r.name == name:
                return r
        raise KeyError(f"no road named {name!r}; roads: {[r.name for r in self.roads]}")

    def _on_any_road(self, corners: np.ndarray, margin_m: float) -> bool:
        for r in self.roads:
            c, s = np.cos(r.heading_rad), np.sin(r.heading_rad)
            rel = corners - np.array(r.start_xy)
            along = rel @ np.array([c, s])
            across = rel @ np.array([-s, c])
            hw = r.half_width_m + margin_m
            if along.max() > -margin_m and along.min() < r.length_m + margin_m \
                    and across.max() > -hw and across.min() < hw:
                return True
        return False

    def add_roadside(self, road: Road, rng: np.random.Generator, *, s0_m: float = 0.0,
                     s1_m: float | None = None, parked_cars: bool = True,
                     barrier_fraction: float = 0.3) -> None:
        """Line both sides of ``road`` with buildings set back from the kerb, barrier segments
        at the kerb and parked cars on the shoulder, skipping anything that would lie on
        another road (intersections stay clear)."""
        s1_m = road.length_m if s1_m is None else s1_m
        for side in (-1.0, 1.0):
            s = s0_m + rng.uniform(0.0, 10.0)
            while s < s1_m:
                length = rng.uniform(10.0, 25.0)
                setback = rng.uniform(3.0, 8.0)
                depth = rng.uniform(6.0, 12.0)
                lateral = side * (road.half_width_m + setback + depth / 2)
                xy = road.point(s + length / 2, lateral)
                box = Box(float(xy[0]), float(xy[1]), road.heading_rad, length, depth,
                          rng.uniform(4.0, 15.0), "building")
                self._try_add(box, exclude=road)
                s += length + rng.uniform(4.0, 15.0)
            s = s0_m + rng.uniform(0.0, 30.0)
            while s < s1_m:
                if rng.uniform() < barrier_fraction:
                    length = rng.uniform(8.0, 20.0)
                    xy = road.point(s + length / 2, side * (road.half_width_m + 0.6))
                    self._try_add(Box(float(xy[0]), float(xy[1]), road.heading_rad, length, 0.4,
                                      0.9, "barrier"), exclude=road)
                    s += length
                elif parked_cars and rng.uniform() < 0.4:
                    xy = road.point(s + 2.25, side * (road.half_width_m + 1.4))
                    self._try_add(Box(float(xy[0]), float(xy[1]), road.heading_rad, 4.5, 1.8,
                                      1.5, "parked_car"), exclude=road)
                    s += 4.5
                s += rng.uniform(10.0, 30.0)

    def _try_add(self, box: Box, exclude: Road) -> None:
        others = Layout([r for r in self.roads if r is not exclude])
        if not others._on_any_road(box.corners(), margin_m=2.0) and \
                not self._on_any_road_strict(box, exclude):
            self.boxes.append(box)

    @staticmethod
    def _on_any_road_strict(box: Box, road: Road) -> bool:
        return Layout([road])._on_any_road(box.corners(), margin_m=-0.05)
