"""Multi-vehicle: a longer route through several encounters with limited room to manoeuvre:
a slow leader with oncoming traffic in the passing lane, an oncoming car that swerves, and a
car cutting across at an intersection, between parked cars and barriers."""

import numpy as np

from ..layout import Road
from .base import EGO_START_S_M, Scenario, ScenarioBuilder
from .encounters import crossing, oncoming, slow_leader


def build(seed: int, *, ego_speed_mps: tuple[float, float] = (8.0, 11.0)) -> Scenario:
    b = ScenarioBuilder("multi_vehicle", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    main = Road("main", (0.0, 0.0), 0.0, 700.0)
    x_c = b.draw("intersection_s_m", 400.0, 440.0)
    side = 1.0 if b.rng.uniform() < 0.5 else -1.0
    b.info["cross_from_left"] = float(side > 0)
    h = 150.0
    cross = Road("cross", (x_c, side * h), -side * np.pi / 2, 2 * h)
    b.layout.roads += [main, cross]
    b.layout.add_roadside(main, b.rng, barrier_fraction=0.5)
    b.layout.add_roadside(cross, b.rng)
    slow_leader(b, main, 0.0, top_speed_mps=(3.0, 4.5))
    # Oncoming traffic about where the ego would catch the leader: the overtake must wait.
    catch = EGO_START_S_M + b.info["lead_gap_m"] * v_e / (v_e - b.info["lead_top_speed_mps"])
    oncoming(b, main, 0.0, v_e, name="oncoming1", meet_s_m=float(np.clip(catch + b.rng.uniform(-10, 20), 40, 200)))
    oncoming(b, main, 0.0, v_e, name="swerver", meet_s_m=b.draw("swerve_meet_s_m", 260.0, 320.0),
             swerve_offset_m=(-2.6, -0.9))
    crossing(b, main, cross, 0.0, v_e, name="cutoff")
    route = main.lane_route(0, s1_m=520.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 40.0)
