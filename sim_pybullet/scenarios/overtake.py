"""Overtake: a slow car ahead in the ego's lane accelerates at a slower pace than the ego,
toward a lower top speed; the ego must pass it in the opposite lane."""

from ..layout import Road
from .base import Scenario, ScenarioBuilder
from .encounters import slow_leader


def build(seed: int, *, ego_speed_mps: tuple[float, float] = (8.0, 12.0)) -> Scenario:
    b = ScenarioBuilder("overtake", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    road = Road("main", (0.0, 0.0), 0.0, 320.0)
    b.layout.roads.append(road)
    b.layout.add_roadside(road, b.rng)
    slow_leader(b, road, 0.0)
    route = road.lane_route(0, s1_m=280.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 20.0)
