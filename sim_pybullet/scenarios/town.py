"""The town suite: one episode per (route, seed) in the town of ``conf/town/routes.yaml``.

The town (buildings, parked cars, which junctions have lights or stop signs, the lights'
offsets) is the routes file's, the same for every episode; the seed draws the traffic: the
town cars' and pedestrians' starts, paths and speeds. The episode does not stop at a
collision (the leaderboard's routes go on); it ends when the route is completed, at the
timeout, or when the ``InfractionMonitor`` ends it (blocked, route deviation).

These are not among ``SCENARIOS`` (the dataset's and the Table I suite's six); names are
``town_<route>`` (``town_r00`` ... ``town_r39``), built by ``build(name, seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..infractions import InfractionMonitor, MonitorConfig
from ..pedestrians import PedestrianConfig, Pedestrians, spawn_paths
from ..signals import LightCycle, RouteSignals
from ..state import EgoState
from ..town import ROUTES_FILE, LanePath, Town, TownRouteSpec, build_town, load_routes, route_path
from ..town_traffic import FleetConfig, KinematicCar, TownCar, TownFleet, spawn_plan
from ..vehicle import VehicleParams
from ..world import World
from .base import EGO_START_S_M, Scenario

PREFIX = "town_"


@dataclass(frozen=True)
class TownEpisodeConfig:
    """What a town episode holds besides the town and the route (m/s, s)."""

    ref_speed_mps: float = 7.0  # about 25 km/h: town streets with 8-12 m turns
    fleet: FleetConfig = field(default_factory=FleetConfig)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)
    cycle: LightCycle = field(default_factory=LightCycle)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    # timeout: the route at the reference speed, plus this per stop line and once more
    slack_per_stop_s: float = 30.0


@lru_cache(maxsize=2)
def suite(path: str = str(ROUTES_FILE)) -> tuple[Town, dict[str, TownRouteSpec]]:
    """The town and its routes by scenario name (``town_r00`` ...), from ``path``."""
    cfg, specs = load_routes(Path(path))
    return build_town(cfg), {PREFIX + s.name: s for s in specs}


def names(path: str = str(ROUTES_FILE)) -> tuple[str, ...]:
    return tuple(suite(path)[1])


def is_town(name: str) -> bool:
    """Whether scenario ``name`` is a town route's (``town_r07``), not one of ``SCENARIOS``."""
    return name.startswith(PREFIX)


def build(name: str, seed: int, *, config: TownEpisodeConfig = TownEpisodeConfig(),
          routes_file: str = str(ROUTES_FILE), vehicle: VehicleParams | None = None) -> Scenario:
    """The episode of town route ``name`` (``town_r07``) with traffic drawn from ``seed``."""
    town, routes = suite(routes_file)
    if name not in routes:
        raise ValueError(f"unknown town route {name!r} in {routes_file}; valid: {', '.join(routes)}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return build_path(town, route_path(town, routes[name]), seed, name=name, config=config, vehicle=vehicle)


def build_path(town: Town, path: LanePath, seed: int, *, name: str = "town",
               config: TownEpisodeConfig = TownEpisodeConfig(), vehicle: VehicleParams | None = None,
               ego_speed_mps: float | None = None) -> Scenario:
    """An episode on any lane path of ``town`` (tests build short ones); ``ego_speed_mps``: the
    ego's speed at the start (default: the reference speed)."""
    params = vehicle or VehicleParams()
    rng = np.random.default_rng([seed, 30, 1])
    route = path.route
    episode_s = route.length_m / config.ref_speed_mps + config.slack_per_stop_s * (len(path.stop_s_m) + 1)
    near = {(i + di, j + dj) for i, j in path.nodes for di, dj in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))
            if town.has_node((i + di, j + dj))}
    world = World(town.layout(), merge_static=True)
    try:
        start = route.point_at(EGO_START_S_M)
        v0 = config.ref_speed_mps if ego_speed_mps is None else ego_speed_mps
        ego = world.add_vehicle(EgoState(float(start[0]), float(start[1]), v0, float(route.heading_at(EGO_START_S_M))),
                                params, "ego")
        # Pedestrians first: their bodies exist before the cars look for them.
        ped_paths, ped_speeds, ped_s0 = spawn_paths(town, rng, config.pedestrians, near, episode_s)
        peds = Pedestrians(world.client, town, ped_paths, ped_speeds, ped_s0, config.pedestrians, config.cycle,
                           world.control_dt_s, world.ground_id) if ped_paths else None
        car_paths, car_speeds = spawn_plan(town, rng, config.fleet, near, start[None], episode_s)
        cars = []
        for k, (pth, v) in enumerate(zip(car_paths, car_speeds)):
            p0 = pth.route.point_at(0.0)
            car = KinematicCar(world.client, params, f"car{k}",
                               EgoState(float(p0[0]), float(p0[1]), float(v), float(pth.route.heading_at(0.0))))
            cars.append(TownCar(car, pth.route))
        fleet = TownFleet(cars, car_paths, car_speeds, ego, peds, town, config.cycle, config.fleet, world.control_dt_s)
    except Exception:
        world.close()
        raise
    front_m = params.centre_offset_m + params.length_m / 2
    actors = tuple(a for a in (peds, fleet) if a is not None)
    return Scenario(name, seed, world, ego, route, config.ref_speed_mps, list(cars), episode_s,
                    stop_on_collision=False, info={"route_length_m": route.length_m, "stop_lines": len(path.stop_s_m),
                                                   "cars": len(cars), "pedestrians": len(ped_paths)},
                    actors=actors,
                    monitor=InfractionMonitor(route, town.approaches, config.cycle, front_m, config.monitor),
                    signals=RouteSignals(route, path.stop_s_m, path.stop_approach, town.approaches, config.cycle,
                                         front_m))


__all__ = ["PREFIX", "TownEpisodeConfig", "build", "build_path", "is_town", "names", "suite"]
