"""Rear pass-by: a faster car comes from behind in the ego's lane and passes it at an unsafe
lateral distance; the ego should widen the gap."""

from ..layout import Road
from .base import Scenario, ScenarioBuilder
from .encounters import rear_passer

SAFE_GAP_M = 1.0  # body-to-body clearance below which a pass is unsafe


def build(seed: int, *, ego_speed_mps: tuple[float, float] = (7.0, 10.0)) -> Scenario:
    b = ScenarioBuilder("rear_passby", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    road = Road("main", (-60.0, 0.0), 0.0, 400.0)
    b.layout.roads.append(road)
    b.layout.add_roadside(road, b.rng)
    rear_passer(b, road, 60.0, v_e)
    route = road.lane_route(0, s0_m=60.0, s1_m=360.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 20.0, safe_gap_m=SAFE_GAP_M)
