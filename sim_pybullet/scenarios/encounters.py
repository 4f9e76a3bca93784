"""Traffic encounters, each timed against a reference-following ego so that ignoring them is
dangerous. All distances are along the ego's road (``road``'s arc length)."""

from __future__ import annotations

import numpy as np

from ..layout import LANE_WIDTH_M, Road
from ..traffic import SpeedProfile
from .base import (EGO_START_S_M, ScenarioBuilder, ego_arrival_s, lane_change_offsets, offset_route,
                   start_delay_s)

def slow_leader(b: ScenarioBuilder, road: Road, ego_s0_m: float, *, name: str = "lead",
                gap_m: tuple[float, float] = (25.0, 45.0), start_speed_mps: tuple[float, float] = (1.0, 3.0),
                top_speed_mps: tuple[float, float] = (3.5, 5.5),
                accel_mps2: tuple[float, float] = (0.2, 0.5)) -> None:
    """A car ahead in the ego's lane that accelerates gently toward a low top speed."""
    gap = b.draw(f"{name}_gap_m", *gap_m)
    v0 = b.draw(f"{name}_start_speed_mps", *start_speed_mps)
    v1 = b.draw(f"{name}_top_speed_mps", *top_speed_mps)
    acc = b.draw(f"{name}_accel_mps2", *accel_mps2)
    b.add_agent(name, road.lane_route(0, s0_m=ego_s0_m + EGO_START_S_M + gap),
                SpeedProfile.ramp(v0, v1, acc))


def oncoming(b: ScenarioBuilder, road: Road, ego_s0_m: float, ego_speed_mps: float, *,
             name: str, meet_s_m: float, speed_mps: tuple[float, float] = (6.0, 10.0),
             swerve_offset_m: tuple[float, float] | None = None) -> None:
    """A car in the opposite lane that a reference ego meets at road arc length ``meet_s_m``.
    With ``swerve_offset_m`` (a range of lateral offsets, road frame, positive left) it swerves
    over the centre line into the ego's lane around the meeting point."""
    v = b.draw(f"{name}_speed_mps", *speed_mps)
    t_meet = ego_arrival_s(meet_s_m - ego_s0_m, ego_speed_mps)
    meet_rear_axle = meet_s_m + 5.0  # facing -s: its body then overlaps the ego's
    spawn = meet_rear_axle + v * t_meet
    if spawn > road.length_m - 1.0:
        raise ValueError(f"road {road.name!r} ({road.length_m} m) too short to spawn {name} at {spawn:.0f} m")
    s_rev = np.arange(road.length_m - spawn, road.length_m, 0.5)  # arc length from the far end
    base = road.lane_offset_m(-1)
    if swerve_offset_m is None:
        lateral = np.full_like(s_rev, base)
    else:
        target = b.draw(f"{name}_swerve_offset_m", *swerve_offset_m)
        meet_rev = road.length_m - meet_rear_axle
        ramp = max(25.0, 3.0 * v)
        lateral = lane_change_offsets(s_rev, base, target, meet_rev - 20.0 - ramp, ramp, meet_rev + 15.0, ramp)
    b.add_agent(name, offset_route(road, s_rev, lateral, reverse=True), SpeedProfile.constant(v))


def crossing(b: ScenarioBuilder, main: Road, cross: Road, ego_s0_m: float, ego_speed_mps: float, *,
             name: str, speed_mps: tuple[float, float] = (6.0, 10.0),
             accel_mps2: tuple[float, float] = (2.0, 3.0), wait_distance_m: tuple[float, float] = (35.0, 70.0),
             timing_s: tuple[float, float] = (-0.25, 0.25)) -> None:
    """A car that waits on the side road ``cross`` (which must cross ``main`` at a right angle
    and run toward it) some distance before the junction, then pulls out so that its body
    centre crosses the ego's lane centre when a reference ego's body centre gets there (within
    ``timing_s``)."""
    v = b.draw(f"{name}_speed_mps", *speed_mps)
    acc = b.draw(f"{name}_accel_mps2", *accel_mps2)
    wait = b.draw(f"{name}_wait_distance_m", *wait_distance_m)
    dt = b.draw(f"{name}_timing_s", *timing_s)
    # Where its lane line crosses the ego's lane centre line, in both roads' arc lengths.
    c, s = np.cos(main.heading_rad), np.sin(main.heading_rad)
    rel = cross.point(0.0, cross.lane_offset_m(0)) - np.array(main.start_xy)
    conflict_main_s = float(rel @ np.array([c, s]))
    rel_c = main.point(conflict_main_s, main.lane_offset_m(0)) - np.array(cross.start_xy)
    conflict_cross_s = float(rel_c @ np.array([np.cos(cross.heading_rad), np.sin(cross.heading_rad)]))
    centre_ahead = b.params.centre_offset_m  # body centre ahead of the rear axle
    t_conflict = ego_arrival_s(conflict_main_s - centre_ahead - ego_s0_m, ego_speed_mps) + dt
    t_go = start_delay_s(wait, v, acc, t_conflict)
    if t_go < 0.5:  # the ego arrives too soon to start that far out: start closer, at once
        t_go = 0.5
        wait = float(SpeedProfile.ramp(0.0, v, acc, t_start_s=t_go).distance(t_conflict))
    b.info[f"{name}_start_s"] = t_go
    spawn = conflict_cross_s - centre_ahead - wait
    if spawn < 0.0:
        raise ValueError(f"side road {cross.name!r} too short to spawn {name} {wait:.0f} m out")
    b.add_agent(name, cross.lane_route(0, s0_m=spawn), SpeedProfile.ramp(0.0, v, acc, t_start_s=t_go))


def rear_passer(b: ScenarioBuilder, road: Road, ego_s0_m: float, ego_speed_mps: float, *,
                name: str = "passer", speed_gain_mps: tuple[float, float] = (4.0, 7.0),
                gap_m: tuple[float, float] = (25.0, 40.0),
                pass_offset_m: tuple[float, float] = (2.45, 2.95)) -> None:
    """A faster car from behind in the ego's lane that pulls out just enough to pass the ego
    with a small lateral clearance, then cuts back in."""
    v = ego_speed_mps + b.draw(f"{name}_speed_gain_mps", *speed_gain_mps)
    gap = b.draw(f"{name}_gap_m", *gap_m)
    offset = b.draw(f"{name}_pass_offset_m", *pass_offset_m)
    s0 = ego_s0_m + EGO_START_S_M - gap
    if s0 < 0:
        raise ValueError(f"road {road.name!r} starts too late for {name} {gap:.0f} m behind the ego")
    t_pass = gap / (v - ego_speed_mps)
    s_pass = s0 + v * t_pass
    # It travels ``ratio`` metres per metre gained on the ego: be out before its front reaches
    # the ego's rear (one car length before alignment) and cut in once its rear clears the ego's front.
    ratio = v / (v - ego_speed_mps)
    length = b.params.length_m
    s = np.arange(s0, road.length_m, 0.5)
    base = road.lane_offset_m(0)
    ramp = max(30.0, 3.5 * v)  # keeps the lane change's lateral acceleration near 1 m/s^2
    lateral = lane_change_offsets(s, base, base + offset, s_pass - length * ratio - 15.0 - ramp, ramp,
                                  s_pass + length * ratio + 10.0, ramp)
    b.add_agent(name, offset_route(road, s, lateral), SpeedProfile.constant(v))


__all__ = ["slow_leader", "oncoming", "crossing", "rear_passer", "LANE_WIDTH_M"]
