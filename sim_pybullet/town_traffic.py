"""Town cars: car-sized boxes driving seeded random lane paths through the town, keeping gaps
and obeying the lights and stop signs. Scripted and kinematic: each car's state is its arc
length and speed along its own lane path, and the fleet moves its body there every control
tick (``resetBasePositionAndOrientation``, as for the pedestrians); the physics does not drive
them. They react only to what lies on their own path ahead (vehicles, the ego included, and
pedestrians) and to their stop lines; they do not negotiate.

Per control tick, for all cars at once (``TownFleet.update``):

- gap: the path ahead of the front bumper, sampled every ``sample_m``, is blocked where a
  vehicle disc (three per vehicle along its body) or a pedestrian lies within the corridor;
  the target speed is capped by ``sqrt(2 b (gap - standstill))``, ``b`` = ``decel_mps2``;
- stop lines: red stops the car at the line; yellow stops it if it can at ``decel_mps2``;
  a stop sign stops it until it has stood ``stop_hold_s``, then it goes;
- speed: toward the target within ``accel_mps2`` and ``max_decel_mps2``; the arc length
  advances by the mean speed over the tick.

A car that reaches the end of its path, or stands still for ``stuck_s`` (a gridlock), leaves
the town: its body moves far outside and it stops moving.

Why kinematic: 16 simulated racecars cost ~45 ms of physics per tick on the development
machine, 16 moved boxes well under 1 ms. The ego is simulated as everywhere; it collides with
these bodies as with any static body (a contact; the box does not yield).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from .route import PolylineBundle, Route
from .signals import RED, STOP, YELLOW, LightCycle, approach_states
from .state import EgoState
from .town import HEADING_STEPS, LanePath, Town
from .vehicle import Vehicle, VehicleParams

PARKING_X_M = -1000.0  # where cars that left the town stand, 20 m apart


@dataclass(frozen=True)
class FleetConfig:
    """Town cars of an episode (m, m/s, m/s^2, s)."""

    count: int = 16
    speed_mps: tuple[float, float] = (6.0, 8.0)
    accel_mps2: float = 2.0
    decel_mps2: float = 2.5  # comfortable braking for gaps and stop lines
    max_decel_mps2: float = 6.0  # the most it brakes (the ego's limit)
    standstill_gap_m: float = 2.5  # front bumper to the blocking obstacle, standing
    stop_line_gap_m: float = 1.0  # front bumper to the stop line, standing
    sample_m: float = 1.0
    look_ahead_m: float = 30.0
    vehicle_corridor_m: float = 2.6  # a vehicle disc centre this close to the path ahead blocks it
    pedestrian_corridor_m: float = 2.0
    stop_hold_s: float = 1.0
    stop_speed_mps: float = 0.1
    stuck_s: float = 30.0
    spawn_gap_m: float = 25.0  # between spawn points (rear axles), the ego's included

    def __post_init__(self) -> None:
        if not (isinstance(self.count, int) and self.count >= 0):
            raise ValueError(f"FleetConfig.count must be an integer >= 0, got {self.count!r}")
        if not 0 < self.speed_mps[0] <= self.speed_mps[1]:
            raise ValueError(f"FleetConfig.speed_mps must be (low, high) with 0 < low <= high, got {self.speed_mps}")


class KinematicCar:
    """A car's body box (``params``' length, width and roof height) placed where the fleet
    says; what the closed loop reads of a vehicle: ``body_id``, ``name``, ``params``,
    ``state()`` (rear axle, as ``Vehicle.state``)."""

    def __init__(self, client: int, params: VehicleParams, name: str, state: EgoState):
        self.client = client
        self.params = params
        self.name = name
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[params.length_m / 2, params.width_m / 2,
                                                                params.height_m / 2], physicsClientId=client)
        self.body_id = p.createMultiBody(0, shape, physicsClientId=client)
        self._state = state
        self.place(state)

    def place(self, state: EgoState) -> None:
        pr = self.params
        c, s = np.cos(state.phi_rad), np.sin(state.phi_rad)
        p.resetBasePositionAndOrientation(
            self.body_id, [state.x_m + pr.centre_offset_m * c, state.y_m + pr.centre_offset_m * s, pr.height_m / 2],
            p.getQuaternionFromEuler([0, 0, state.phi_rad]), physicsClientId=self.client)
        self._state = state

    def state(self) -> EgoState:
        return self._state


@dataclass
class TownCar:
    """A town car as the closed loop lists it (``Scenario.traffic``): its ``vehicle`` and
    ``route``. ``update`` does nothing: the ``TownFleet`` actor moves every town car at once,
    since each one's gap depends on the others."""

    vehicle: KinematicCar
    route: Route
    role: str = "town"

    def update(self, t_s: float) -> None:
        """Moved by ``TownFleet.update`` (an actor of the scenario, updated first)."""


def random_lane_nodes(town: Town, rng: np.random.Generator, first: tuple[int, int], second: tuple[int, int],
                      length_m: float) -> list[tuple[int, int]]:
    """Nodes of a random walk on the lanes from edge ``first -> second``, no U-turns, at least
    ``length_m`` long (by edges)."""
    nodes = [first, second]
    while (len(nodes) - 2) * town.config.block_pitch_m < length_m:
        a, b = nodes[-2], nodes[-1]
        back = (a[0] - b[0], a[1] - b[1])
        options = [nb for nb, code in town.neighbours(b) if HEADING_STEPS[code] != back]
        nodes.append(options[int(rng.integers(len(options)))])
    return nodes


def spawn_plan(town: Town, rng: np.random.Generator, config: FleetConfig, near_nodes: set[tuple[int, int]],
               keep_clear_xy: np.ndarray, horizon_s: float) -> tuple[list[LanePath], np.ndarray]:
    """Lane paths for ``config.count`` cars starting on edges that touch ``near_nodes``, at
    least ``spawn_gap_m`` from each other and from ``keep_clear_xy`` (K, 2): (paths, speeds)."""
    edges = sorted({(a, b) for a in near_nodes for b, _ in town.neighbours(a)} |
                   {(b, a) for a in near_nodes for b, _ in town.neighbours(a)})
    speeds = rng.uniform(*config.speed_mps, size=config.count)
    taken = [np.asarray(p, float) for p in np.asarray(keep_clear_xy, float).reshape(-1, 2)]
    paths: list[LanePath] = []
    for k in range(config.count):
        for _ in range(100):
            a, b = edges[int(rng.integers(len(edges)))]
            start = float(rng.uniform(15.0, town.config.block_pitch_m - 15.0))
            nodes = random_lane_nodes(town, rng, a, b, speeds[k] * horizon_s + 100.0)
            path = town.lane_path(nodes, start, town.config.block_pitch_m / 2)
            xy = path.route.points[0]
            if all(np.hypot(*(xy - q)) >= config.spawn_gap_m for q in taken):
                taken.append(xy)
                paths.append(path)
                break
    return paths, speeds[:len(paths)]


class TownFleet:
    """The town cars of one episode; an actor of the scenario (``update(t_s)``; its cars are in
    ``Scenario.traffic``, so ``bodies()`` adds none).

    s_m, v_mps: (N,) each car's arc length along its path and speed; active: (N,) still in town.
    """

    def __init__(self, cars: list[TownCar], paths: list[LanePath], speeds_mps: np.ndarray, ego: Vehicle,
                 pedestrians, town: Town, cycle: LightCycle, config: FleetConfig, dt_s: float):
        self.cars = cars
        self.paths = paths
        self.speeds = np.asarray(speeds_mps, float)
        self.ego = ego
        self.pedestrians = pedestrians
        self.approaches = town.approaches
        self.cycle = cycle
        self.config = config
        self.dt_s = dt_s
        n = len(cars)
        pr = ego.params
        self.front_m = pr.centre_offset_m + pr.length_m / 2
        self.centre_m = pr.centre_offset_m
        self.bundle = PolylineBundle([pth.route for pth in paths]) if n else None
        self.s_m = np.zeros(n)
        self.v_mps = self.speeds.copy()
        self.active = np.ones(n, dtype=bool)
        self.still_s = np.zeros(n)  # time standing still
        self.held_s = np.zeros(n)  # time stood at the current stop sign
        k_max = max([len(pth.stop_s_m) for pth in paths] + [0])
        self.stop_s = np.full((n, k_max + 1), np.inf)  # padded with a stop line at infinity
        self.stop_a = np.zeros((n, k_max + 1), dtype=int)
        for k, pth in enumerate(paths):
            self.stop_s[k, :len(pth.stop_s_m)] = pth.stop_s_m
            self.stop_a[k, :len(pth.stop_s_m)] = pth.stop_approach
        self.ptr = np.zeros(n, dtype=int)
        self.offsets_d = np.arange(0.0, config.look_ahead_m + 1e-9, config.sample_m)  # (D,)

    def bodies(self) -> dict[int, tuple[str, str]]:
        return {}

    def _discs(self, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(V, 3, 2) three disc centres along each body, from rear axles xy (V, 2)."""
        along = self.centre_m + np.array([-1.5, 0.0, 1.5])
        h = np.stack([np.cos(heading), np.sin(heading)], -1)
        return xy[:, None, :] + along[None, :, None] * h[:, None, :]

    def target_speed(self, t_s: float) -> np.ndarray:
        """(N,) each car's target speed now: its own, capped by the gap and its next stop line."""
        cfg = self.config
        n = len(self.cars)
        s_front = self.s_m + self.front_m
        xy = self.bundle.point_at(self.s_m)
        heading = self.bundle.heading_at(self.s_m)
        ego = self.ego.state()
        discs = self._discs(np.concatenate([xy[self.active], [[ego.x_m, ego.y_m]]]),
                            np.concatenate([heading[self.active], [ego.phi_rad]]))
        obs_xy = discs.reshape(-1, 2)
        owner = np.repeat(np.concatenate([np.flatnonzero(self.active), [-1]]), 3)  # the ego: -1
        radius = np.full(len(obs_xy), cfg.vehicle_corridor_m)
        if self.pedestrians is not None:
            peds = self.pedestrians.active_positions()
            obs_xy = np.concatenate([obs_xy, peds])
            owner = np.concatenate([owner, np.full(len(peds), -2)])
            radius = np.concatenate([radius, np.full(len(peds), cfg.pedestrian_corridor_m)])
        ahead = self.bundle.point_at(s_front[:, None] + self.offsets_d)  # (N, D, 2)
        d = np.linalg.norm(ahead[:, :, None, :] - obs_xy[None, None], axis=-1)  # (N, D, K)
        blocked = (d < radius) & (owner[None, None, :] != np.arange(n)[:, None, None])
        hit = blocked.any(axis=2)  # (N, D)
        gap = np.where(hit.any(axis=1), self.offsets_d[np.argmax(hit, axis=1)], np.inf)
        v_ref = np.minimum(self.speeds, np.sqrt(2 * cfg.decel_mps2 * np.maximum(gap - cfg.standstill_gap_m, 0.0)))
        # Stop lines: pass those behind the front bumper, then obey the next one.
        rows = np.arange(n)
        passed = self.stop_s[rows, self.ptr] < s_front
        self.ptr += passed
        self.held_s[passed] = 0.0
        line_s = self.stop_s[rows, self.ptr]
        dl = line_s - s_front
        a = self.stop_a[rows, self.ptr]
        state = approach_states(self.approaches, self.cycle, t_s)[a]
        v = self.v_mps
        can_stop = v ** 2 / (2 * cfg.decel_mps2) < dl - cfg.stop_line_gap_m
        must = np.isfinite(line_s) & ((state == RED) | ((state == YELLOW) & can_stop))
        stop_sign = self.approaches.control[a] == STOP
        at_line = (dl < cfg.stop_line_gap_m + 2.0) & (v < cfg.stop_speed_mps)
        self.held_s = np.where(stop_sign & at_line, self.held_s + self.dt_s, 0.0)
        cleared = stop_sign & (self.held_s >= cfg.stop_hold_s)
        self.ptr += cleared
        must &= ~cleared
        v_line = np.sqrt(2 * cfg.decel_mps2 * np.maximum(dl - cfg.stop_line_gap_m, 0.0))
        return np.where(must, np.minimum(v_ref, v_line), v_ref)

    def update(self, t_s: float) -> None:
        cfg = self.config
        if not self.active.any():
            return
        v_ref = self.target_speed(t_s)
        v_new = np.clip(v_ref, self.v_mps - cfg.max_decel_mps2 * self.dt_s, self.v_mps + cfg.accel_mps2 * self.dt_s)
        v_new = np.where(self.active, np.maximum(v_new, 0.0), 0.0)
        self.s_m = self.s_m + 0.5 * (self.v_mps + v_new) * self.dt_s
        self.v_mps = v_new
        self.still_s = np.where(v_new < cfg.stop_speed_mps, self.still_s + self.dt_s, 0.0)
        leave = self.active & ((self.s_m >= self.bundle.lengths_m - 5.0) | (self.still_s >= cfg.stuck_s))
        xy = self.bundle.point_at(self.s_m)
        heading = self.bundle.heading_at(self.s_m)
        for k in np.flatnonzero(self.active):
            car = self.cars[k].vehicle
            if leave[k]:
                self.active[k] = False
                car.place(EgoState(PARKING_X_M, -20.0 * k, 0.0, 0.0))
                continue
            yaw_rate = float(heading[k] - car.state().phi_rad) / self.dt_s
            car.place(EgoState(float(xy[k, 0]), float(xy[k, 1]), float(v_new[k]), float(heading[k]), yaw_rate))


__all__ = ["FleetConfig", "KinematicCar", "TownCar", "TownFleet", "random_lane_nodes", "spawn_plan"]
