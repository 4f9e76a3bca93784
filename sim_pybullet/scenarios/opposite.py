"""Opposite direction: an oncoming car swerves over the centre line into the ego's lane,
a near miss for an ego that keeps its lane."""

from ..layout import Road
from .base import Scenario, ScenarioBuilder
from .encounters import oncoming


def build(seed: int, *, ego_speed_mps: tuple[float, float] = (8.0, 12.0)) -> Scenario:
    b = ScenarioBuilder("opposite", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    road = Road("main", (0.0, 0.0), 0.0, 360.0)
    b.layout.roads.append(road)
    b.layout.add_roadside(road, b.rng)
    meet = b.draw("meet_s_m", 90.0, 150.0)
    # Swerve target: the ego's lane centre (-1.75 m) +- 0.85 m, so the bodies (2.32 m wide)
    # overlap, while a gap remains on one side or the other.
    oncoming(b, road, 0.0, v_e, name="oncoming", meet_s_m=meet, swerve_offset_m=(-2.6, -0.9))
    route = road.lane_route(0, s1_m=300.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 20.0)
