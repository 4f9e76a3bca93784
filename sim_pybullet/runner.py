"""The closed loop: observe -> driver.act(observation) -> world step, recorded in an EpisodeLog."""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .lidar import Lidar, LidarConfig, LidarScan
from .route import Route
from .signals import SignalAhead
from .state import Command, EgoState
from .traffic import LqrPathFollower

if TYPE_CHECKING:
    from .scenarios.base import Scenario


@dataclass(frozen=True)
class Observation:
    """What a driver sees at one control tick."""

    t_s: float
    ego: EgoState
    steering_rad: float  # the ego's current (rate-limited) steering angle
    route: Route  # reference route, world frame
    ref_speed_mps: float
    scan: LidarScan | None  # None unless the driver asks for lidar
    # the next stop line on the route and its light or sign (``signals.SignalAhead``), in the
    # town for drivers that declare ``reads_signals = True``; None for every other driver,
    # elsewhere and after the last stop line
    signal: SignalAhead | None = None


@runtime_checkable
class Driver(Protocol):
    """Anything that turns observations into commands. A driver that may use the town's lights
    and stop signs says so with ``reads_signals = True``; without it ``Observation.signal`` is
    None (the attribute is optional, so it is not a protocol member)."""

    name: str
    needs_lidar: bool

    def reset(self, scenario: "Scenario") -> None:
        """Called once before the episode; privileged drivers may read the scenario."""

    def act(self, observation: Observation) -> Command: ...


class ReferenceDriver:
    """Tracks the reference route at the reference speed and ignores everything else."""

    name = "reference"
    needs_lidar = False
    reads_signals = False  # blind to lights and signs as to the traffic

    def __init__(self) -> None:
        self._follower: LqrPathFollower | None = None

    def reset(self, scenario: "Scenario") -> None:
        self._follower = LqrPathFollower(scenario.ego.params.wheelbase_m, dt_s=scenario.world.control_dt_s)

    def act(self, observation: Observation) -> Command:
        return self._follower.command(observation.ego, observation.route, observation.ref_speed_mps)


@dataclass(frozen=True)
class Contact:
    """The start of a contact between the ego and another body."""

    t_s: float
    body_id: int
    name: str  # vehicle or pedestrian name, or the static box's kind
    kind: str  # "vehicle" | "static" | "pedestrian"
    x_m: float  # a contact point on the ego, world frame
    y_m: float


@dataclass
class EpisodeLog:
    """Everything recorded in one episode; arrays have one row per control tick (T).

    ego: (T, 5) ``[x, y, v, phi, yaw_rate]`` before the tick's command; command: (T, 2)
    ``[v_cmd, delta_cmd]`` as the driver gave it; agents: (T, M, 4) ``[x, y, phi, v]`` of the
    other vehicles; gap_m: (T,) closest distance between the ego's and any other vehicle's
    collision shapes after the tick (inf beyond 30 m); tick_s: (T,) wall time of the driver's act;
    stage_s: wall time summed per stage of the loop (lidar cast, driver, traffic, physics).
    """

    scenario: str
    seed: int
    driver: str
    dt_s: float
    route_xy: np.ndarray
    ref_speed_mps: float
    safe_gap_m: float
    agent_names: list[str]
    t_s: list[float] = field(default_factory=list)
    ego: list[np.ndarray] = field(default_factory=list)
    command: list[tuple[float, float]] = field(default_factory=list)
    agents: list[np.ndarray] = field(default_factory=list)
    gap_m: list[float] = field(default_factory=list)
    tick_s: list[float] = field(default_factory=list)
    contacts: list[Contact] = field(default_factory=list)
    lidar_snapshots: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, (N, 3) world)
    stage_s: dict[str, float] = field(default_factory=lambda: {"lidar": 0.0, "driver": 0.0,
                                                                 "traffic": 0.0, "physics": 0.0})
    completion: float = 0.0
    end_reason: str = "running"  # route_completed | collision | timeout | error (| blocked | route_deviation: town)
    error: str | None = None
    infractions: list = field(default_factory=list)  # the scenario monitor's events (infractions.Infraction)

    def arrays(self) -> dict[str, np.ndarray]:
        n, m = len(self.t_s), len(self.agent_names)
        return {"t_s": np.asarray(self.t_s), "ego": np.asarray(self.ego).reshape(n, 5),
                "command": np.asarray(self.command).reshape(n, 2),
                "agents": np.asarray(self.agents).reshape(n, m, 4),
                "gap_m": np.asarray(self.gap_m), "tick_s": np.asarray(self.tick_s)}

    @property
    def collisions(self) -> int:
        """Distinct contact events with other participants."""
        return sum(c.kind == "vehicle" for c in self.contacts)

    @property
    def static_collisions(self) -> int:
        return sum(c.kind == "static" for c in self.contacts)

    @property
    def pedestrian_collisions(self) -> int:
        return sum(c.kind == "pedestrian" for c in self.contacts)

    @property
    def min_gap_m(self) -> float:
        return float(min(self.gap_m)) if self.gap_m else float("inf")

    @property
    def duration_s(self) -> float:
        return float(len(self.t_s) * self.dt_s)


def run_episode(scenario: "Scenario", driver: Driver, *, lidar_config: LidarConfig | None = None,
                lidar_rng: np.random.Generator | None = None,
                snapshot_times_s: tuple[float, ...] = (), max_ticks: int | None = None) -> EpisodeLog:
    """Drive ``scenario`` with ``driver`` until the route is completed, a collision (when the
    scenario stops on one) or the timeout; ``max_ticks`` cuts it shorter (``end_reason``
    'truncated'). A failure inside the loop (a PyBullet error, a driver exception) ends the
    episode with ``end_reason='error'`` and the message recorded."""
    world, ego = scenario.world, scenario.ego
    others = [a.vehicle for a in scenario.traffic]
    # body id -> (name, contact kind): the traffic's vehicles, the layout's boxes, the actors' bodies
    bodies = {b: (kind, "static") for b, kind in world.static_kinds.items()}
    bodies.update({v.body_id: (v.name, "vehicle") for v in others})
    for actor in scenario.actors:
        bodies.update(actor.bodies())
    log = EpisodeLog(scenario.name, scenario.seed, driver.name, world.control_dt_s,
                     scenario.route.points.copy(), scenario.ref_speed_mps, scenario.safe_gap_m,
                     [v.name for v in others])
    signals = scenario.signals if getattr(driver, "reads_signals", False) else None
    lidar = None
    if driver.needs_lidar or snapshot_times_s:
        lidar = Lidar(ego, lidar_config, rng=lidar_rng)
    snapshots = sorted(snapshot_times_s)
    touching: set[int] = set()
    n_scenario_ticks = int(round(scenario.episode_s / world.control_dt_s))
    n_ticks = n_scenario_ticks if max_ticks is None else min(n_scenario_ticks, max_ticks)
    goal_s = scenario.route.length_m - scenario.goal_margin_m
    try:
        driver.reset(scenario)
        for _ in range(n_ticks):
            t = world.time_s
            state = ego.state()
            t0 = time.perf_counter()
            scan = lidar.scan() if lidar is not None and (driver.needs_lidar or
                                                          (snapshots and t >= snapshots[0] - 1e-9)) else None
            log.stage_s["lidar"] += time.perf_counter() - t0
            if scan is not None and snapshots and t >= snapshots[0] - 1e-9:
                snapshots.pop(0)
                log.lidar_snapshots.append((t, scan.points_world()))
            obs = Observation(t, state, ego.steering_rad(), scenario.route, scenario.ref_speed_mps,
                              scan if driver.needs_lidar else None,
                              None if signals is None else signals.ahead(t, state))
            t0 = time.perf_counter()
            command = driver.act(obs)
            t1 = time.perf_counter()
            log.tick_s.append(t1 - t0)
            log.stage_s["driver"] += t1 - t0
            ego.set_command(command)
            for actor in scenario.actors:
                actor.update(t)
            for agent in scenario.traffic:
                agent.update(t)
            log.stage_s["traffic"] += time.perf_counter() - t1
            log.t_s.append(t)
            log.ego.append(np.array([state.x_m, state.y_m, state.v_mps, state.phi_rad,
                                     state.yaw_rate_radps]))
            log.command.append((command.v_mps, command.delta_rad))
            log.agents.append(np.array([[s.x_m, s.y_m, s.phi_rad, s.v_mps]
                                        for s in (v.state() for v in others)]).reshape(-1, 4))
            t0 = time.perf_counter()
            world.step()
            log.stage_s["physics"] += time.perf_counter() - t0
            log.gap_m.append(min((world.gap_m(ego.body_id, v.body_id) for v in others),
                                 default=float("inf")))
            now = world.contacts(ego.body_id)
            started = [Contact(world.time_s, body, *bodies.get(body, ("?", "static")), *now[body])
                       for body in sorted(now.keys() - touching)]
            log.contacts.extend(started)
            touching = set(now)
            after = ego.state()
            s_now = scenario.route.project(np.array([after.x_m, after.y_m])).s_m
            log.completion = max(log.completion, min(1.0, s_now / goal_s))
            if log.contacts and scenario.stop_on_collision:
                log.end_reason = "collision"
                break
            if scenario.monitor is not None:
                ended = scenario.monitor.observe(world.time_s, after, started)
                log.infractions = list(scenario.monitor.events)
                if ended is not None:
                    log.end_reason = ended
                    break
            if s_now >= goal_s:
                log.end_reason = "route_completed"
                break
        else:
            log.end_reason = "truncated" if n_ticks < n_scenario_ticks else "timeout"
    except Exception as exc:  # noqa: BLE001 - one episode's failure must not stop a rollout
        log.end_reason = "error"
        log.error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"
    return log
