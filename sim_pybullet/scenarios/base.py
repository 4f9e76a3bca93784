"""What a scenario is, and the pieces the six scenarios are built from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..layout import Layout, Road
from ..route import Route
from ..state import EgoState
from ..traffic import LqrPathFollower, SpeedProfile, TrafficAgent
from ..vehicle import Vehicle, VehicleParams
from ..world import World

EGO_START_S_M = 10.0  # ego spawns this far along its lane, at its reference speed


@dataclass
class Scenario:
    """A built world with the ego, its reference, the traffic and the end conditions.

    The reference-following ego is at ``route`` arc length ``EGO_START_S_M + ref_speed * t``;
    scenarios time their traffic against that, so ignoring the traffic is dangerous.
    """

    name: str
    seed: int
    world: World
    ego: Vehicle
    route: Route
    ref_speed_mps: float
    traffic: list[TrafficAgent]
    episode_s: float
    safe_gap_m: float = 1.0  # closer than this to another vehicle counts as unsafe
    goal_margin_m: float = 5.0  # route completed within this of the route's end
    stop_on_collision: bool = True
    info: dict[str, float] = field(default_factory=dict)  # the seed's draws, for reports
    # The town's extras (``scenarios.town``); the six scenarios have none:
    # actors: updated every tick before the traffic (``update(t_s)``), naming their bodies for
    #   the contacts (``bodies() -> {body_id: (name, contact kind)}``): pedestrians, the town cars' fleet;
    # monitor: ``observe(t_s, ego_state, new_contacts) -> end reason | None`` after every step,
    #   its ``events`` recorded in the log (``infractions.InfractionMonitor``);
    # signals: ``ahead(t_s, ego_state)``, the observation's ``signal`` (``signals.RouteSignals``).
    actors: tuple = ()
    monitor: Any = None
    signals: Any = None

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> "Scenario":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class AgentSpec:
    name: str
    route: Route  # starts at the agent's spawn point
    profile: SpeedProfile


class ScenarioBuilder:
    """Collects a layout and agent specs, then builds the World and its vehicles."""

    def __init__(self, name: str, seed: int, params: VehicleParams | None = None):
        self.name = name
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.params = params or VehicleParams()
        self.layout = Layout()
        self.agents: list[AgentSpec] = []
        self.info: dict[str, float] = {}

    def draw(self, key: str, low: float, high: float) -> float:
        """A uniform draw, recorded in ``info`` under ``key``."""
        value = float(self.rng.uniform(low, high))
        self.info[key] = value
        return value

    def add_agent(self, name: str, route: Route, profile: SpeedProfile) -> None:
        self.agents.append(AgentSpec(name, route, profile))

    def build(self, route: Route, ref_speed_mps: float, episode_s: float, **kwargs) -> Scenario:
        world = World(self.layout)
        try:
            start = route.point_at(EGO_START_S_M)
            ego = world.add_vehicle(EgoState(float(start[0]), float(start[1]), ref_speed_mps,
                                             float(route.heading_at(EGO_START_S_M))), self.params, "ego")
            traffic = []
            for spec in self.agents:
                p0 = spec.route.point_at(0.0)
                v = world.add_vehicle(EgoState(float(p0[0]), float(p0[1]), float(spec.profile.speed(0.0)),
                                               float(spec.route.heading_at(0.0))), self.params, spec.name)
                follower = LqrPathFollower(self.params.wheelbase_m, dt_s=world.control_dt_s)
                traffic.append(TrafficAgent(v, spec.route, spec.profile, follower, spec.name))
        except Exception:
            world.close()
            raise
        return Scenario(self.name, self.seed, world, ego, route, ref_speed_mps, traffic, episode_s,
                        info=dict(self.info), **kwargs)


def empty_road(episode_s: float = 30.0, ref_speed_mps: float = 10.0) -> Scenario:
    """A straight road with scenery and no traffic: a 120 m route to drive at ``ref_speed_mps``
    (tests, and a baseline for planners)."""
    b = ScenarioBuilder("empty_road", 0)
    road = Road("main", (0.0, 0.0), 0.0, 150.0)
    b.layout.roads.append(road)
    b.layout.add_roadside(road, b.rng)
    return b.build(road.lane_route(0, s1_m=120.0), ref_speed_mps, episode_s=episode_s)


def ego_arrival_s(route_s_m: float, ref_speed_mps: float) -> float:
    """When a reference-following ego's rear axle reaches arc length ``route_s_m``."""
    return (route_s_m - EGO_START_S_M) / ref_speed_mps


def smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, a cosine blend between: lateral manoeuvres without kinks."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def offset_route(road: Road, s_m: np.ndarray, lateral_m: np.ndarray, reverse: bool = False) -> Route:
    """A route along ``road`` at the given lateral offsets; ``reverse`` drives it from the far
    end (s_m then counts from that end)."""
    if reverse:
        return Route(road.point(road.length_m - s_m, lateral_m))
    return Route(road.point(s_m, lateral_m))


def lane_change_offsets(s_m: np.ndarray, base_m: float, target_m: float, s_out_m: float,
                        ramp_out_m: float, s_back_m: float, ramp_back_m: float) -> np.ndarray:
    """Lateral offsets: ``base`` -> ``target`` over [s_out, s_out + ramp_out], hold, and back
    to ``base`` over [s_back, s_back + ramp_back]."""
    out = smoothstep((s_m - s_out_m) / ramp_out_m)
    back = smoothstep((s_m - s_back_m) / ramp_back_m)
    return base_m + (target_m - base_m) * (out - back)


def start_delay_s(distance_m: float, speed_mps: float, accel_mps2: float, arrive_s: float) -> float:
    """Standing start: when to leave so as to cover ``distance_m`` by ``arrive_s``, accelerating
    at ``accel_mps2`` up to ``speed_mps``. Negative if it is already too late."""
    d_acc = speed_mps ** 2 / (2 * accel_mps2)
    if distance_m >= d_acc:
        travel = speed_mps / accel_mps2 + (distance_m - d_acc) / speed_mps
    else:
        travel = np.sqrt(2 * distance_m / accel_mps2)
    return arrive_s - travel
