"""Overtake: a slow car ahead in the ego's lane accelerates at a slower pace than the ego,
toward a lower top speed; the ego must pass it in the opposite lane, where an oncoming car
arrives about when a reference ego would catch the leader, so the pass has to be timed (pulled
out too early, the ego meets it head-on; the paper's DWA "collided violently" here)."""

import numpy as np

from ..layout import Road
from .base import EGO_START_S_M, Scenario, ScenarioBuilder
from .encounters import oncoming, slow_leader


def build(seed: int, *, ego_speed_mps: tuple[float, float] = (8.0, 12.0),
          oncoming_speed_mps: tuple[float, float] = (8.0, 12.0),
          meet_offset_m: tuple[float, float] = (-10.0, 25.0)) -> Scenario:
    b = ScenarioBuilder("overtake", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    road = Road("main", (0.0, 0.0), 0.0, 320.0)
    b.layout.roads.append(road)
    b.layout.add_roadside(road, b.rng)
    slow_leader(b, road, 0.0)
    # Where a reference ego would reach the leader, were the leader at its top speed all along
    # (it starts slower, so the real catch comes a little earlier): the oncoming car meets the
    # reference ego within meet_offset_m of that point, at a closing speed of 16-24 m/s.
    catch = EGO_START_S_M + b.info["lead_gap_m"] * v_e / (v_e - b.info["lead_top_speed_mps"])
    meet = float(np.clip(catch + b.draw("oncoming_meet_offset_m", *meet_offset_m), 40.0, 200.0))
    oncoming(b, road, 0.0, v_e, name="oncoming", meet_s_m=meet, speed_mps=oncoming_speed_mps)
    route = road.lane_route(0, s1_m=280.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 20.0)
