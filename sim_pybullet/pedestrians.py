"""Pedestrians: box bodies about a person's size that the lidar sees, walking scripted, seeded
paths on the town's sidewalks and crossing the roads at crosswalks and, sometimes, mid-block.

Paths are random walks on the sidewalk graph (``sidewalk_graph``): its nodes are the corners
of the blocks' sidewalks, ``Town.config.sidewalk_offset_m`` from both road centre lines; its
edges run along the sidewalks, across the arms of an intersection (crosswalks) and, where a
junction lacks an arm, straight on along the outer sidewalk. While walking along a road a
pedestrian crosses it mid-block with ``midblock_probability``, to go on along the other side.

Behaviour (scripted, not reactive): each pedestrian walks at its own constant speed; at a
crosswalk of a signalled intersection it waits at the kerb until the cars it walks parallel to
have green for at least the time it needs to cross; at stop-sign crosswalks and mid-block it
crosses without waiting or looking. A pedestrian that a vehicle touches is knocked down: it is
taken out of the world (moved below the ground, where nothing touches it) so that the contact
is one event and no car is left stuck against it.

Bodies are static (mass 0) boxes moved every control tick with ``resetBasePositionAndOrientation``:
cars collide with them (a contact, as with a building), and the lidar's rays hit them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from .route import Polyline, PolylineBundle
from .signals import LIGHT, LightCycle
from .town import Town

KNOCKED_DOWN_Z_M = -20.0  # where a knocked-down pedestrian's body goes


@dataclass(frozen=True)
class PedestrianConfig:
    """Pedestrians of a town episode (sizes in m, speeds in m/s)."""

    count: int = 60
    width_m: float = 0.5
    depth_m: float = 0.5
    height_m: float = 1.7
    speed_mps: tuple[float, float] = (1.0, 1.6)
    midblock_probability: float = 0.2  # per sidewalk edge walked along a road

    def __post_init__(self) -> None:
        if not (isinstance(self.count, int) and self.count >= 0):
            raise ValueError(f"PedestrianConfig.count must be an integer >= 0, got {self.count!r}")
        if not (0 < self.speed_mps[0] <= self.speed_mps[1]):
            raise ValueError(f"PedestrianConfig.speed_mps must be (low, high) with 0 < low <= high, got {self.speed_mps}")
        if not 0 <= self.midblock_probability <= 1:
            raise ValueError(f"PedestrianConfig.midblock_probability must lie in [0, 1], got {self.midblock_probability}")


@dataclass(frozen=True, eq=False)
class PedestrianPath:
    """One pedestrian's walk.

    line: the walk's polyline; crossings: (K, 5) rows ``[s_start_m,
    s_end_m, node_i, node_j, axis]`` of each road crossing, in order, with node -1 and axis -1
    for those that wait for no light (mid-block, stop-sign intersections); axis: the traffic
    axis (0: lanes along x, 1: along y) the pedestrian walks parallel to, whose green it waits for.
    """

    line: Polyline
    crossings: np.ndarray

    @property
    def length_m(self) -> float:
        return self.line.length_m


# Sidewalk graph: a corner is (i, j, sx, sy), sx, sy in {-1, +1}: the corner of node (i, j)'s
# quadrant (sx, sy). Edge kinds:
WALK, CROSSWALK = 0, 1


def corner_xy(town: Town, corner: tuple[int, int, int, int]) -> np.ndarray:
    i, j, sx, sy = corner
    w = town.config.sidewalk_offset_m
    return np.array([town.xs_m[i] + sx * w, town.ys_m[j] + sy * w])


def sidewalk_graph(town: Town) -> dict[tuple, list[tuple[tuple, int, tuple | None]]]:
    """Corner -> [(neighbour corner, edge kind, crossing info)]; crossing info for a crosswalk
    is ``(node_i, node_j, axis walked parallel to)``; for a sidewalk along a road, ``("road",)``
    marks an edge that may be left mid-block (None: a short corner segment)."""
    cfg = town.config
    nx, ny = cfg.nodes_x, cfg.nodes_y
    graph: dict[tuple, list] = {}

    def add(a, b, kind, info):
        graph.setdefault(a, []).append((b, kind, info))
        graph.setdefault(b, []).append((a, kind, info))

    for i in range(nx):
        for j in range(ny):
            for s in (-1, 1):
                # across the arm of the x road on side s (walking along y), or straight on
                a, b = (i, j, s, 1), (i, j, s, -1)
                add(a, b, *((CROSSWALK, (i, j, 1)) if 0 <= i + s < nx else (WALK, None)))
                # across the arm of the y road on side s (walking along x)
                a, b = (i, j, 1, s), (i, j, -1, s)
                add(a, b, *((CROSSWALK, (i, j, 0)) if 0 <= j + s < ny else (WALK, None)))
                if i + 1 < nx:  # along road h_j, side s
                    add((i, j, 1, s), (i + 1, j, -1, s), WALK, ("road",))
                if j + 1 < ny:  # along road v_i, side s
                    add((i, j, s, 1), (i, j + 1, s, -1), WALK, ("road",))
    return graph


def _mirror(town: Town, a: tuple, b: tuple) -> tuple[tuple, tuple]:
    """The same sidewalk edge on the other side of its road."""
    if a[1] == b[1]:  # along an x road: flip sy
        return (a[0], a[1], a[2], -a[3]), (b[0], b[1], b[2], -b[3])
    return (a[0], a[1], -a[2], a[3]), (b[0], b[1], -b[2], b[3])


def random_walk(town: Town, graph: dict, rng: np.random.Generator, start: tuple, length_m: float,
                midblock_probability: float) -> PedestrianPath:
    """A walk from corner ``start`` of at least ``length_m``, no immediate turning back."""
    pts = [corner_xy(town, start)]
    crossings: list[list[float]] = []
    s = 0.0
    here, prev = start, None
    while s < length_m:
        options = [e for e in graph[here] if e[0] != prev] or graph[here]
        nb, kind, info = options[int(rng.integers(len(options)))]
        a_xy, b_xy = corner_xy(town, here), corner_xy(town, nb)
        if kind == WALK and info == ("road",) and rng.uniform() < midblock_probability:
            f = rng.uniform(0.25, 0.75)
            ma, mb = _mirror(town, here, nb)
            m_xy = a_xy + f * (b_xy - a_xy)
            m2_xy = corner_xy(town, ma) + f * (corner_xy(town, mb) - corner_xy(town, ma))
            s_cross = s + float(np.hypot(*(m_xy - a_xy)))
            width = float(np.hypot(*(m2_xy - m_xy)))
            crossings.append([s_cross, s_cross + width, -1, -1, -1])
            pts += [m_xy, m2_xy, corner_xy(town, mb)]
            s = s_cross + width + float(np.hypot(*(corner_xy(town, mb) - m2_xy)))
            here, prev = mb, ma
            continue
        seg = float(np.hypot(*(b_xy - a_xy)))
        if kind == CROSSWALK:
            i, j, axis = info
            signalled = town.control[i, j] == LIGHT
            crossings.append([s, s + seg, i if signalled else -1, j if signalled else -1, axis if signalled else -1])
        pts.append(b_xy)
        s += seg
        here, prev = nb, here
    return PedestrianPath(Polyline(np.asarray(pts)), np.asarray(crossings, float).reshape(-1, 5))


def spawn_paths(town: Town, rng: np.random.Generator, config: PedestrianConfig, near_nodes: set[tuple[int, int]],
                horizon_s: float) -> tuple[list[PedestrianPath], np.ndarray, np.ndarray]:
    """``config.count`` walks starting at corners of ``near_nodes``, each long enough for
    ``horizon_s`` at its speed: (paths, speeds (P,), initial arc lengths (P,), somewhere along
    the first edge so that they do not start in step)."""
    graph = sidewalk_graph(town)
    starts = sorted(c for c in graph if (c[0], c[1]) in near_nodes) or sorted(graph)
    speeds = rng.uniform(*config.speed_mps, size=config.count)
    paths, s0 = [], []
    for k in range(config.count):
        start = starts[int(rng.integers(len(starts)))]
        path = random_walk(town, graph, rng, start, speeds[k] * horizon_s + 100.0, config.midblock_probability)
        first = path.crossings[0, 0] if len(path.crossings) else path.line.s[1]
        s0.append(rng.uniform(0.0, max(first, 1e-3)))
        paths.append(path)
    return paths, speeds, np.asarray(s0)


class Pedestrians:
    """The pedestrians of one episode in a PyBullet client; an actor of the scenario
    (``update(t_s)`` every control tick, ``bodies()`` for the contact names)."""

    def __init__(self, client: int, town: Town, paths: list[PedestrianPath], speeds_mps: np.ndarray,
                 s0_m: np.ndarray, config: PedestrianConfig, cycle: LightCycle, dt_s: float, ground_id: int):
        self.client = client
        self.town = town
        self.config = config
        self.cycle = cycle
        self.dt_s = dt_s
        self.ground_id = ground_id
        n = len(paths)
        self.speeds = np.asarray(speeds_mps, float)
        self.s = np.asarray(s0_m, float).copy()
        self.length = np.array([pth.length_m for pth in paths])
        self.bundle = PolylineBundle([pth.line for pth in paths]) if n else None
        k_max = max([len(pth.crossings) for pth in paths] + [1])
        self.cross = np.full((n, k_max + 1, 5), -1.0)  # padded with a crossing at infinity
        self.cross[:, :, 0] = np.inf
        for k, pth in enumerate(paths):
            self.cross[k, :len(pth.crossings)] = pth.crossings
        self.ptr = (self.cross[:, :, 0] < self.s[:, None]).sum(axis=1)  # the next crossing of each
        self.active = np.ones(n, dtype=bool)
        half = [config.depth_m / 2, config.width_m / 2, config.height_m / 2]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        xy, heading = self.positions_and_headings()
        self.body_ids = [p.createMultiBody(0, shape, basePosition=[float(x), float(y), config.height_m / 2],
                                           baseOrientation=p.getQuaternionFromEuler([0, 0, float(h)]),
                                           physicsClientId=client)
                         for (x, y), h in zip(xy, heading)]
        self._names = {b: (f"pedestrian{k}", "pedestrian") for k, b in enumerate(self.body_ids)}

    def bodies(self) -> dict[int, tuple[str, str]]:
        return dict(self._names)

    def positions_and_headings(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) positions and (P,) headings of every pedestrian (knocked-down ones too)."""
        if self.bundle is None:
            return np.zeros((0, 2)), np.zeros(0)
        return self.bundle.point_at(self.s), self.bundle.heading_at(self.s)

    def active_positions(self) -> np.ndarray:
        """(P_active, 2): where the standing pedestrians are (for the town cars' gaps)."""
        return self.positions_and_headings()[0][self.active]

    def allowed(self, t_s: float) -> np.ndarray:
        """(P,) whether each pedestrian may start its next crossing now: no light to wait for,
        or the parallel traffic's green lasts long enough to cross."""
        nxt = self.cross[np.arange(len(self.s)), self.ptr]  # (P, 5)
        node_i, node_j, axis = nxt[:, 2].astype(int), nxt[:, 3].astype(int), nxt[:, 4].astype(int)
        light = node_i >= 0
        offset = self.town.light_offset_s[np.maximum(node_i, 0), np.maximum(node_j, 0)]
        green_left = self.cycle.green_left_s(t_s, offset, np.maximum(axis, 0))
        need = (nxt[:, 1] - nxt[:, 0]) / self.speeds
        return ~light | (green_left >= need)

    def update(self, t_s: float) -> None:
        c = self.client
        for k in np.flatnonzero(self.active):  # knocked down by a vehicle in the last step
            if any(cp[2] != self.ground_id for cp in p.getContactPoints(bodyA=self.body_ids[k], physicsClientId=c)):
                self.active[k] = False
                p.resetBasePositionAndOrientation(self.body_ids[k], [-1000.0 - 2.0 * k, 0.0, KNOCKED_DOWN_Z_M],
                                                  [0, 0, 0, 1], physicsClientId=c)
        rows = np.arange(len(self.s))
        s_next = np.where(self.active, self.s + self.speeds * self.dt_s, self.s)
        start = self.cross[rows, self.ptr, 0]
        wait = (s_next > start) & (self.s <= start) & ~self.allowed(t_s)
        s_next = np.where(wait, start, s_next)
        self.ptr += (s_next > start) & self.active
        self.s = np.minimum(s_next, self.length)
        xy, heading = self.positions_and_headings()
        z = self.config.height_m / 2
        for k in np.flatnonzero(self.active):
            p.resetBasePositionAndOrientation(self.body_ids[k], [float(xy[k, 0]), float(xy[k, 1]), z],
                                              p.getQuaternionFromEuler([0, 0, float(heading[k])]), physicsClientId=c)


__all__ = ["CROSSWALK", "PedestrianConfig", "PedestrianPath", "Pedestrians", "WALK", "corner_xy", "random_walk",
           "sidewalk_graph", "spawn_paths"]
