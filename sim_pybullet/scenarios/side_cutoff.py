"""Side cut-off: the ego drives straight toward an intersection; a car waiting on the side
road, hidden by the corner buildings, pulls out and crosses the ego's lane just as it arrives.
``side='left'`` sends it from the ego's left, ``'right'`` from its right."""

import numpy as np

from ..layout import Road
from .base import Scenario, ScenarioBuilder
from .encounters import crossing

SIDE_ROAD_HALF_LENGTH_M = 150.0


def build(seed: int, *, side: str = "left", ego_speed_mps: tuple[float, float] = (8.0, 12.0)) -> Scenario:
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    b = ScenarioBuilder(f"side_cutoff_{side}", seed)
    v_e = b.draw("ego_speed_mps", *ego_speed_mps)
    main = Road("main", (0.0, 0.0), 0.0, 300.0)
    x_c = b.draw("intersection_s_m", 100.0, 150.0)
    h = SIDE_ROAD_HALF_LENGTH_M
    if side == "left":  # from +y toward -y
        cross = Road("cross", (x_c, h), -np.pi / 2, 2 * h)
    else:
        cross = Road("cross", (x_c, -h), np.pi / 2, 2 * h)
    b.layout.roads += [main, cross]
    b.layout.add_roadside(main, b.rng)
    b.layout.add_roadside(cross, b.rng)
    crossing(b, main, cross, 0.0, v_e, name="cutoff")
    route = main.lane_route(0, s1_m=260.0)
    return b.build(route, v_e, episode_s=route.length_m / v_e + 20.0)


def build_left(seed: int, **kwargs) -> Scenario:
    return build(seed, side="left", **kwargs)


def build_right(seed: int, **kwargs) -> Scenario:
    return build(seed, side="right", **kwargs)
