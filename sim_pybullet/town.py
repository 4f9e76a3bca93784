"""The town: a seeded grid of blocks with two-lane roads, intersections, buildings and parked
cars, its stop lines, and lane paths (routes) through it.

Geometry (right-hand traffic, SI units):

- intersections (nodes) ``(i, j)`` lie at ``(xs_m[i], ys_m[j])``, ``block_pitch_m`` apart;
  road ``h{j}`` runs along +x through row j, road ``v{i}`` along +y through column i. Each is a
  ``layout.Road`` with one 3.5 m lane per direction and a ``parking_lane_m`` shoulder, where
  parked cars stand (``Box`` kind ``parked_car``), none within ``parking_clear_m`` of a node;
- sidewalks (``sidewalk_m`` wide) run beside every road; pedestrians walk on their centre
  lines, ``sidewalk_offset_m`` from the road's centre line, and cross at crosswalks centred
  that far from the intersection centre (``sim_pybullet.pedestrians``);
- buildings (``Box`` kind ``building``) line every block behind the sidewalks, so the lidar
  sees a street canyon and the corners hide the cross streets;
- every lane entering an intersection is an *approach* with a stop line ``stop_line_m`` before
  the intersection centre; junctions with three or four arms get traffic lights or, for a
  seeded ``stop_sign_fraction`` of them, all-way stop signs (``sim_pybullet.signals``);
- a lane path through nodes ``n0, n1, ...`` follows the right lane of each edge and turns at
  intersections on arcs of ``right_turn_radius_m`` / ``left_turn_radius_m``: it is a
  ``route.Route``, the one route type the planners and the closed loop already use.

The 40 routes of the suite are node sequences listed in ``conf/town/routes.yaml``
(``load_routes``), so the suite is the same on every machine.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .layout import LANE_WIDTH_M, Box, Layout, Road
from .route import Route
from .signals import LIGHT, NONE, STOP, LightCycle

ROUTES_FILE = Path(__file__).resolve().parent.parent / "conf" / "town" / "routes.yaml"
# The four headings a lane can have on the grid, by code: 0 east (+x), 1 north, 2 west, 3 south.
HEADING_STEPS = ((1, 0), (0, 1), (-1, 0), (0, -1))
PARKED_CAR_SIZE_M = (4.5, 1.8, 1.5)  # length, width, height, as the scenarios' parked cars


@dataclass(frozen=True)
class TownConfig:
    """The town's geometry and its seed; every distance in metres.

    nodes_x, nodes_y: intersections per row and per column (the grid has
    ``(nodes_x - 1) * (nodes_y - 1)`` blocks). The seed draws the buildings, the parked cars,
    which junctions have stop signs and the traffic lights' phase offsets.
    """

    seed: int = 0
    nodes_x: int = 6
    nodes_y: int = 6
    block_pitch_m: float = 100.0  # road centre line to the next
    parking_lane_m: float = 3.0  # the Road's shoulder: parked cars stand on it
    sidewalk_m: float = 3.0
    stop_line_m: float = 11.0  # stop lines this far before the intersection centre
    right_turn_radius_m: float = 8.0
    left_turn_radius_m: float = 12.0
    parking_clear_m: float = 16.0  # no parked car closer than this to an intersection centre
    parked_car_probability: float = 0.35  # per 6.5 m parking slot
    stop_sign_fraction: float = 0.3  # of the junctions with three or four arms
    building_setback_m: tuple[float, float] = (0.5, 3.0)  # behind the sidewalk
    building_length_m: tuple[float, float] = (10.0, 25.0)
    building_gap_m: tuple[float, float] = (2.0, 8.0)
    building_depth_m: tuple[float, float] = (8.0, 18.0)
    building_height_m: tuple[float, float] = (6.0, 25.0)

    def __post_init__(self) -> None:
        if not (isinstance(self.nodes_x, int) and isinstance(self.nodes_y, int)
                and self.nodes_x >= 2 and self.nodes_y >= 2):
            raise ValueError(f"TownConfig.nodes_x/nodes_y must be integers >= 2, got {self.nodes_x}, {self.nodes_y}")
        road_half = LANE_WIDTH_M + self.parking_lane_m
        if not self.stop_line_m > road_half + self.sidewalk_m:
            raise ValueError(f"TownConfig.stop_line_m={self.stop_line_m} must lie beyond the crosswalk "
                             f"(> {road_half + self.sidewalk_m} m from the intersection centre)")
        if not self.block_pitch_m > 2 * (self.parking_clear_m + 10.0):
            raise ValueError(f"TownConfig.block_pitch_m={self.block_pitch_m} leaves no block between roads")
        # a turn's arc starts r + 1.75 m (right) or r - 1.75 m (left) before the intersection
        # centre: after the stop line, so that stop lines lie on the straight lead-in
        for name, sign in (("right_turn_radius_m", 1.0), ("left_turn_radius_m", -1.0)):
            r = getattr(self, name)
            if not (r > LANE_WIDTH_M and r + sign * LANE_WIDTH_M / 2 < self.stop_line_m):
                raise ValueError(f"TownConfig.{name}={r} must exceed {LANE_WIDTH_M} m and start its arc after "
                                 f"the stop line (stop_line_m={self.stop_line_m})")

    @property
    def road_half_width_m(self) -> float:
        return LANE_WIDTH_M + self.parking_lane_m

    @property
    def sidewalk_offset_m(self) -> float:
        """Sidewalk centre line from the road's centre line (and crosswalks from a node's)."""
        return self.road_half_width_m + self.sidewalk_m / 2


@dataclass(frozen=True, eq=False)
class Approaches:
    """The A lanes that enter an intersection, one row each.

    node: (A, 2) int intersection (i, j); heading_code: (A,) 0-3 (``HEADING_STEPS``);
    direction: (A, 2) unit travel direction; line_xy: (A, 2) where the stop line crosses the lane
    centre; axis: (A,) 0 for lanes along x, 1 along y (the light's phase); control: (A,)
    ``signals.NONE`` / ``LIGHT`` / ``STOP``; offset_s: (A,) the node's light phase offset.
    """

    node: np.ndarray
    heading_code: np.ndarray
    direction: np.ndarray
    line_xy: np.ndarray
    axis: np.ndarray
    control: np.ndarray
    offset_s: np.ndarray

    def __len__(self) -> int:
        return len(self.node)

    def index(self, node: tuple[int, int], heading_code: int) -> int:
        """The row of the lane entering ``node`` with ``heading_code``."""
        hit = np.flatnonzero((self.node[:, 0] == node[0]) & (self.node[:, 1] == node[1])
                             & (self.heading_code == heading_code))
        if len(hit) != 1:
            raise KeyError(f"no approach into node {node} heading {heading_code}")
        return int(hit[0])


@dataclass(frozen=True, eq=False)
class LanePath:
    """A path through the town's lanes: its route and the stop lines it crosses.

    nodes: the intersections passed, in order; stop_s_m: (K,) route arc length of each stop line
    it crosses (increasing); stop_approach: (K,) int the approach (``Approaches`` row) of each.
    Only controlled approaches (lights, stop signs) are listed.
    """

    nodes: tuple[tuple[int, int], ...]
    route: Route
    stop_s_m: np.ndarray
    stop_approach: np.ndarray


@dataclass(frozen=True, eq=False)
class Town:
    """A built town (pure data: ``World(town.layout())`` makes its bodies).

    xs_m: (nodes_x,), ys_m: (nodes_y,) node coordinates; control: (nodes_x, nodes_y) the
    junction control of each node (``signals.NONE``/``LIGHT``/``STOP``); light_offset_s:
    (nodes_x, nodes_y) each light's phase offset.
    """

    config: TownConfig
    xs_m: np.ndarray
    ys_m: np.ndarray
    roads: tuple[Road, ...]
    boxes: tuple[Box, ...]
    control: np.ndarray
    light_offset_s: np.ndarray
    approaches: Approaches

    def layout(self) -> Layout:
        """A fresh ``Layout`` of the town's roads and boxes."""
        return Layout(list(self.roads), list(self.boxes))

    def node_xy(self, node: tuple[int, int]) -> np.ndarray:
        return np.array([self.xs_m[node[0]], self.ys_m[node[1]]])

    def has_node(self, node: tuple[int, int]) -> bool:
        return 0 <= node[0] < self.config.nodes_x and 0 <= node[1] < self.config.nodes_y

    def neighbours(self, node: tuple[int, int]) -> list[tuple[tuple[int, int], int]]:
        """The adjacent nodes with the heading code that leads to each."""
        out = []
        for code, (dx, dy) in enumerate(HEADING_STEPS):
            nb = (node[0] + dx, node[1] + dy)
            if self.has_node(nb):
                out.append((nb, code))
        return out

    def lane_path(self, nodes: Sequence[Sequence[int]], start_m: float, end_m: float,
                  spacing_m: float = 0.5) -> LanePath:
        """The right-lane path through ``nodes``: from ``start_m`` along the first edge (from
        ``nodes[0]``) to ``end_m`` along the last (from ``nodes[-2]``), turning on arcs."""
        cfg = self.config
        nodes = tuple((int(n[0]), int(n[1])) for n in nodes)
        if len(nodes) < 2:
            raise ValueError(f"a lane path needs >= 2 nodes, got {nodes}")
        codes = []
        for a, b in zip(nodes[:-1], nodes[1:]):
            step = (b[0] - a[0], b[1] - a[1])
            if step not in HEADING_STEPS or not self.has_node(a) or not self.has_node(b):
                raise ValueError(f"nodes {a} -> {b} are not adjacent intersections of the town")
            codes.append(HEADING_STEPS.index(step))
        if any((c2 - c1) % 4 == 2 for c1, c2 in zip(codes[:-1], codes[1:])):
            raise ValueError(f"lane path {nodes} makes a U-turn")
        if not (0 < start_m < cfg.block_pitch_m and 0 < end_m < cfg.block_pitch_m):
            raise ValueError(f"start_m={start_m} and end_m={end_m} must lie inside an edge (0, {cfg.block_pitch_m})")
        half = LANE_WIDTH_M / 2
        dirs = np.array([HEADING_STEPS[c] for c in codes], dtype=float)  # (E, 2)
        rights = np.stack([dirs[:, 1], -dirs[:, 0]], 1)
        pts = [self.node_xy(nodes[0]) + dirs[0] * start_m + rights[0] * half]
        s_pts = [0.0]  # arc length at each waypoint
        # Stop lines crossed: every controlled intersection entered after the start; each lies
        # on the straight lead-in, after the last waypoint placed before its node's turn.
        stop_s, stop_a = [], []
        for k in range(1, len(codes) + 1):
            if k < len(nodes) - 1:
                row = self.approaches.index(nodes[k], codes[k - 1])
                if self.approaches.control[row] != NONE:
                    stop_s.append(s_pts[-1] + float(np.hypot(*(self.approaches.line_xy[row] - pts[-1]))))
                    stop_a.append(row)
            if k == len(codes) or codes[k] == codes[k - 1]:
                continue
            d_in, d_out = dirs[k - 1], dirs[k]
            corner = self.node_xy(nodes[k]) + (rights[k - 1] + rights[k]) * half
            left = d_in[0] * d_out[1] - d_in[1] * d_out[0] > 0
            r = cfg.left_turn_radius_m if left else cfg.right_turn_radius_m
            p_in = corner - d_in * r
            centre = p_in + (np.array([-d_in[1], d_in[0]]) if left else np.array([d_in[1], -d_in[0]])) * r
            a0 = np.arctan2(*(p_in - centre)[::-1])
            sweep = np.pi / 2 if left else -np.pi / 2
            ang = a0 + np.linspace(0.0, sweep, 25)
            arc = centre + r * np.stack([np.cos(ang), np.sin(ang)], 1)
            s_pts.append(s_pts[-1] + float(np.hypot(*(arc[0] - pts[-1]))))
            s_pts.extend(s_pts[-1] + np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(arc, axis=0).T))])[1:])
            pts.extend(arc)
        pts.append(self.node_xy(nodes[-2]) + dirs[-1] * end_m + rights[-1] * half)
        route = Route.from_waypoints(np.asarray(pts), spacing_m)
        # resampling keeps arc lengths to rounding; the projection near each makes them exact
        stop_s = [route.project_near(self.approaches.line_xy[a], s, 2.0, 2.0).s_m for s, a in zip(stop_s, stop_a)]
        return LanePath(nodes, route, np.asarray(stop_s, float), np.asarray(stop_a, int))


@dataclass(frozen=True)
class TownRouteSpec:
    """One route of the suite: a node sequence and where it starts and ends on its first and
    last edges (m from ``nodes[0]`` and from ``nodes[-2]``)."""

    name: str
    nodes: tuple[tuple[int, int], ...]
    start_m: float = 20.0
    end_m: float = 50.0


def build_town(config: TownConfig = TownConfig()) -> Town:
    """The town of ``config`` (cached: the same config gives the same, shared, immutable town)."""
    return _build_town(config)


@lru_cache(maxsize=4)
def _build_town(cfg: TownConfig) -> Town:
    rng = np.random.default_rng([cfg.seed, 30])
    xs = np.arange(cfg.nodes_x) * cfg.block_pitch_m
    ys = np.arange(cfg.nodes_y) * cfg.block_pitch_m
    span_x, span_y = xs[-1], ys[-1]
    roads = tuple([Road(f"h{j}", (0.0, float(y)), 0.0, float(span_x), shoulder_m=cfg.parking_lane_m)
                   for j, y in enumerate(ys)] +
                  [Road(f"v{i}", (float(x), 0.0), np.pi / 2, float(span_y), shoulder_m=cfg.parking_lane_m)
                   for i, x in enumerate(xs)])
    boxes: list[Box] = []
    # Buildings: a row behind the sidewalk on both sides of every road edge (block corners
    # overlap, which static boxes may).
    clear = cfg.road_half_width_m + cfg.sidewalk_m
    for road in roads:
        for e in range(int(round(road.length_m / cfg.block_pitch_m))):
            s_end = (e + 1) * cfg.block_pitch_m - clear
            for side in (-1.0, 1.0):
                s = e * cfg.block_pitch_m + clear + rng.uniform(0.0, 4.0)
                while s_end - s >= 4.0:
                    length = min(rng.uniform(*cfg.building_length_m), s_end - s)
                    depth = rng.uniform(*cfg.building_depth_m)
                    xy = road.point(s + length / 2, side * (clear + rng.uniform(*cfg.building_setback_m) + depth / 2))
                    boxes.append(Box(float(xy[0]), float(xy[1]), road.heading_rad, float(length), float(depth),
                                     float(rng.uniform(*cfg.building_height_m)), "building"))
                    s += length + rng.uniform(*cfg.building_gap_m)
    # Parked cars in the parking lane, slot by slot, away from the intersections.
    length, width, height = PARKED_CAR_SIZE_M
    slot = length + 2.0
    lateral = LANE_WIDTH_M + 0.6 + width / 2
    for road in roads:
        n_edges = int(round(road.length_m / cfg.block_pitch_m))
        for e in range(n_edges):
            for side in (-1.0, 1.0):
                s0 = e * cfg.block_pitch_m + cfg.parking_clear_m
                n_slots = int((cfg.block_pitch_m - 2 * cfg.parking_clear_m) // slot)
                take = rng.uniform(size=n_slots) < cfg.parked_car_probability
                for k in np.flatnonzero(take):
                    xy = road.point(s0 + (k + 0.5) * slot, side * lateral)
                    boxes.append(Box(float(xy[0]), float(xy[1]), road.heading_rad, length, width, height, "parked_car"))
    # Junction control: lights at every node with three or four arms, stop signs at a share.
    arms = np.array([[sum(1 for dx, dy in HEADING_STEPS
                          if 0 <= i + dx < cfg.nodes_x and 0 <= j + dy < cfg.nodes_y)
                      for j in range(cfg.nodes_y)] for i in range(cfg.nodes_x)])
    control = np.where(arms >= 3, LIGHT, NONE)
    control[(arms >= 3) & (rng.uniform(size=arms.shape) < cfg.stop_sign_fraction)] = STOP
    offsets = rng.uniform(0.0, LightCycle().cycle_s, size=arms.shape)
    # Approaches: the lane into each node from each existing arm.
    rows = []
    for i in range(cfg.nodes_x):
        for j in range(cfg.nodes_y):
            for code, (dx, dy) in enumerate(HEADING_STEPS):
                if not (0 <= i - dx < cfg.nodes_x and 0 <= j - dy < cfg.nodes_y):
                    continue  # no arm behind this heading
                d = np.array([dx, dy], float)
                right = np.array([d[1], -d[0]])
                line = np.array([xs[i], ys[j]]) - d * cfg.stop_line_m + right * LANE_WIDTH_M / 2
                rows.append(((i, j), code, d, line, code % 2, control[i, j], offsets[i, j]))
    approaches = Approaches(np.array([r[0] for r in rows], int), np.array([r[1] for r in rows], int),
                            np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                            np.array([r[4] for r in rows], int), np.array([r[5] for r in rows], int),
                            np.array([r[6] for r in rows], float))
    for arr in (xs, ys, control, offsets, *(getattr(approaches, f.name) for f in fields(Approaches))):
        arr.setflags(write=False)
    return Town(cfg, xs, ys, roads, tuple(boxes), control, offsets, approaches)


# -- the suite's routes ------------------------------------------------------------------------

def load_routes(path: Path | str = ROUTES_FILE) -> tuple[TownConfig, tuple[TownRouteSpec, ...]]:
    """The town config and the routes listed in ``path`` (``conf/town/routes.yaml``):
    ``town:`` overrides of ``TownConfig`` and ``routes:`` entries ``{name, nodes}`` (and,
    optionally, ``start_m`` / ``end_m``). A bad entry raises ``ValueError`` naming the file
    and the key."""
    from omegaconf import OmegaConf

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"town routes file {path} does not exist")
    raw = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    if not isinstance(raw, Mapping) or "routes" not in raw:
        raise ValueError(f"{path}: needs a 'routes' list (and optionally 'town')")
    town_kw = dict(raw.get("town") or {})
    known = {f.name for f in fields(TownConfig)}
    bad = sorted(set(town_kw) - known)
    if bad:
        raise ValueError(f"{path}: town.{bad[0]} is not a TownConfig field; choose from {', '.join(sorted(known))}")
    town_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in town_kw.items()}
    cfg = TownConfig(**town_kw)
    specs = []
    for k, entry in enumerate(raw["routes"]):
        if not isinstance(entry, Mapping) or "name" not in entry or "nodes" not in entry:
            raise ValueError(f"{path}: routes[{k}] needs 'name' and 'nodes', got {entry!r}")
        extra = sorted(set(entry) - {"name", "nodes", "start_m", "end_m"})
        if extra:
            raise ValueError(f"{path}: routes[{k}].{extra[0]} is unknown; keys: name, nodes, start_m, end_m")
        specs.append(TownRouteSpec(str(entry["name"]), tuple((int(n[0]), int(n[1])) for n in entry["nodes"]),
                                   **{key: float(entry[key]) for key in ("start_m", "end_m") if key in entry}))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: route names repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")
    return cfg, tuple(specs)


def route_path(town: Town, spec: TownRouteSpec) -> LanePath:
    return town.lane_path(spec.nodes, spec.start_m, spec.end_m)


def routes_digest(town: Town, specs: Sequence[TownRouteSpec]) -> str:
    """sha1 of every route's node sequence and its length rounded to 0.1 m: equal on every
    machine for the same suite."""
    text = ";".join(f"{s.name}:{list(s.nodes)}:{route_path(town, s).route.length_m:.1f}" for s in specs)
    return hashlib.sha1(text.encode()).hexdigest()


def count_turns(nodes: Sequence[tuple[int, int]]) -> int:
    steps = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(nodes[:-1], nodes[1:])]
    return sum(s1 != s2 for s1, s2 in zip(steps[:-1], steps[1:]))


def generate_routes(town: Town, n: int, seed: int, *, min_m: float = 300.0, max_m: float = 800.0,
                    start_m: float = 20.0, end_m: float = 50.0) -> list[TownRouteSpec]:
    """``n`` distinct simple paths (no node twice) with at least one turn and a length in
    [min_m, max_m], drawn with ``seed``: how ``conf/town/routes.yaml`` was made
    (``python -m sim_pybullet.town``)."""
    rng = np.random.default_rng(seed)
    cfg = town.config
    out: list[TownRouteSpec] = []
    seen: set[tuple] = set()
    while len(out) < n:
        node = (int(rng.integers(cfg.nodes_x)), int(rng.integers(cfg.nodes_y)))
        nodes = [node]
        target = rng.uniform(min_m, max_m)
        while True:
            options = [nb for nb, _ in town.neighbours(nodes[-1]) if nb not in nodes]  # simple: no U-turn
            if not options:
                break
            nodes.append(options[int(rng.integers(len(options)))])
            if len(nodes) >= 3 and route_length_estimate(cfg, len(nodes), start_m, end_m) >= target:
                break
        if len(nodes) < 3 or tuple(nodes) in seen or count_turns(nodes) < 1:
            continue
        spec = TownRouteSpec(f"r{len(out):02d}", tuple(nodes), start_m, end_m)
        length = route_path(town, spec).route.length_m
        if min_m <= length <= max_m:
            seen.add(tuple(nodes))
            out.append(spec)
    return out


def route_length_estimate(cfg: TownConfig, n_nodes: int, start_m: float, end_m: float) -> float:
    """Length of a lane path through ``n_nodes`` nodes ignoring the turns' shortcuts."""
    return (n_nodes - 2) * cfg.block_pitch_m - start_m + end_m


def routes_yaml(config: TownConfig, specs: Sequence[TownRouteSpec]) -> str:
    lines = ["# The town suite's 40 routes (sim_pybullet.town.load_routes): node sequences through the",
             "# town's intersections (i, j). Made once by `python -m sim_pybullet.town` (generate_routes,",
             "# seed 30); fixed here so that the suite is the same on every machine.",
             f"town: {{seed: {config.seed}}}", "routes:"]
    for s in specs:
        lines.append(f"  - {{name: {s.name}, nodes: {[list(n) for n in s.nodes]}}}".replace("'", ""))
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    """Print a routes file for the default town (the one in conf/town/routes.yaml)."""
    cfg = TownConfig()
    print(routes_yaml(cfg, generate_routes(build_town(cfg), 40, seed=30)), end="")


if __name__ == "__main__":
    main()


__all__ = ["Approaches", "LanePath", "ROUTES_FILE", "Town", "TownConfig", "TownRouteSpec", "build_town",
           "count_turns", "generate_routes", "load_routes", "route_path", "routes_digest"]
