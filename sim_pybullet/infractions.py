"""Infractions of a route and its driving score, counted as the CARLA Autonomous Driving
Leaderboard counts them.

Scoring (CARLA Autonomous Driving Leaderboard 1.0, "Evaluation and metrics",
https://leaderboard.carla.org/evaluation_v1_0/ ; the same values are the ``PENALTY_*``
constants of the released leaderboard's ``leaderboard/utils/statistics_manager.py``, where an
early pre-release had others):

- route completion ``R``: the fraction of the route's length driven, in [0, 1];
- infraction penalty ``P = prod_j c_j ** n_j`` over infraction types j with ``n_j``
  occurrences and coefficients ``c``: collision with a pedestrian 0.50, with a vehicle 0.60,
  with the layout (static scenery: buildings, parked cars) 0.65, running a red light 0.70,
  running a stop sign 0.80;
- driving score ``R * P``.

Route deviation (more than ``deviation_m`` = 30 m from the route, the leaderboard's threshold)
and being blocked end the route with no coefficient of their own: they cost the completion that
is left. The leaderboard calls an agent blocked after 180 s without motion; the town uses 60 s
without progress along the route (issue 30), ``MonitorConfig.blocked_s``.

How events are detected (``InfractionMonitor``, once per control tick after the physics step):

- collisions: each new contact of the ego (``runner.Contact``) by the kind of body touched;
  a further contact with the same body within ``same_body_s`` is the same collision, as the
  leaderboard ignores repeated collisions with one actor for a few seconds;
- red light: the ego's front bumper crosses an approach's stop line, in its lane (within
  ``lane_half_m`` of the lane centre) and heading its way (within 45 deg), while that light is
  red (yellow is allowed);
- stop sign: the same crossing of a stop-sign approach without a tick, since the front bumper
  came within ``stop_zone_m`` of the line, at a speed below ``stop_speed_mps`` (0.1 m/s, the
  leaderboard's);
- blocked: the route arc length reached has not grown by ``progress_m`` for ``blocked_s``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .route import Route
from .signals import LIGHT, RED, STOP, LightCycle
from .state import EgoState

COLLISION_PEDESTRIAN = "collision_pedestrian"
COLLISION_VEHICLE = "collision_vehicle"
COLLISION_LAYOUT = "collision_layout"
RED_LIGHT = "red_light"
STOP_SIGN = "stop_sign"
BLOCKED = "blocked"
ROUTE_DEVIATION = "route_deviation"
KINDS = (COLLISION_PEDESTRIAN, COLLISION_VEHICLE, COLLISION_LAYOUT, RED_LIGHT, STOP_SIGN, BLOCKED, ROUTE_DEVIATION)
# The leaderboard's penalty coefficients; the kinds without one end the route instead.
PENALTY: Mapping[str, float] = MappingProxyType({
    COLLISION_PEDESTRIAN: 0.50,
    COLLISION_VEHICLE: 0.60,
    COLLISION_LAYOUT: 0.65,
    RED_LIGHT: 0.70,
    STOP_SIGN: 0.80,
})
ENDS_ROUTE = (BLOCKED, ROUTE_DEVIATION)
# runner.Contact.kind -> infraction kind
CONTACT_KINDS: Mapping[str, str] = MappingProxyType({
    "pedestrian": COLLISION_PEDESTRIAN, "vehicle": COLLISION_VEHICLE, "static": COLLISION_LAYOUT})


@dataclass(frozen=True)
class Infraction:
    """One event: when, which kind (``KINDS``), what with (a body's name, or the intersection),
    and where the ego was (world xy, m)."""

    t_s: float
    kind: str
    what: str
    x_m: float
    y_m: float

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Infraction.kind={self.kind!r} is unknown; choose from {', '.join(KINDS)}")


@dataclass(frozen=True)
class RouteScore:
    """completion: R in [0, 1]; infraction_penalty: P in (0, 1]; driving_score: R * P;
    counts: occurrences per kind of ``KINDS``."""

    completion: float
    infraction_penalty: float
    driving_score: float
    counts: Mapping[str, int]


def count(events: Iterable[Infraction]) -> dict[str, int]:
    """Occurrences per kind, every kind of ``KINDS`` present (0 where none)."""
    out = dict.fromkeys(KINDS, 0)
    for e in events:
        out[e.kind] += 1
    return out


def infraction_penalty(counts: Mapping[str, int]) -> float:
    """``prod_j PENALTY[j] ** counts[j]``; kinds without a coefficient count 1. An unknown
    kind raises ``KeyError`` naming it."""
    bad = sorted(set(counts) - set(KINDS))
    if bad:
        raise KeyError(f"unknown infraction kind {bad[0]!r}; choose from {', '.join(KINDS)}")
    return float(np.prod([PENALTY.get(k, 1.0) ** int(n) for k, n in counts.items()]))


def route_score(completion: float, events: Iterable[Infraction]) -> RouteScore:
    """The leaderboard's score of one route: ``driving_score = completion * penalty``."""
    if not 0.0 <= completion <= 1.0:
        raise ValueError(f"completion={completion!r} must lie in [0, 1]")
    counts = count(events)
    penalty = infraction_penalty(counts)
    return RouteScore(float(completion), penalty, float(completion) * penalty, MappingProxyType(counts))


@dataclass(frozen=True)
class MonitorConfig:
    """Thresholds of the event detectors (m, s, m/s)."""

    same_body_s: float = 5.0
    lane_half_m: float = 2.5
    stop_zone_m: float = 8.0
    stop_speed_mps: float = 0.1
    blocked_s: float = 60.0
    progress_m: float = 1.0
    deviation_m: float = 30.0


class InfractionMonitor:
    """Detects a route's events tick by tick (``observe``), keeping them in ``events``.

    approaches: the town's ``Approaches``; front_m: rear axle to front bumper of the ego.
    """

    def __init__(self, route: Route, approaches, cycle: LightCycle, front_m: float,
                 config: MonitorConfig = MonitorConfig()):
        self.route = route
        self.approaches = approaches
        self.cycle = cycle
        self.front_m = front_m
        self.config = config
        self.events: list[Infraction] = []
        self._last_contact_s: dict[int, float] = {}
        self._prev_along: np.ndarray | None = None
        self._stopped = np.zeros(len(approaches), dtype=bool)
        self._best_s = -np.inf
        self._best_t = 0.0

    def observe(self, t_s: float, ego: EgoState, contacts: Sequence) -> str | None:
        """Record this tick's events; returns the end reason (``blocked``, ``route_deviation``)
        when one ends the route, else None. ``contacts``: the ``runner.Contact`` that started
        this tick."""
        cfg = self.config
        for c in contacts:
            last = self._last_contact_s.get(c.body_id)
            self._last_contact_s[c.body_id] = c.t_s
            if last is not None and c.t_s - last < cfg.same_body_s:
                continue
            self.events.append(Infraction(c.t_s, CONTACT_KINDS[c.kind], c.name, c.x_m, c.y_m))
        self._stop_lines(t_s, ego)
        proj = self.route.project(np.array([ego.x_m, ego.y_m]))
        if abs(proj.lateral_m) > cfg.deviation_m:
            self.events.append(Infraction(t_s, ROUTE_DEVIATION, "route", ego.x_m, ego.y_m))
            return ROUTE_DEVIATION
        if proj.s_m > self._best_s + cfg.progress_m or self._best_s == -np.inf:
            self._best_s, self._best_t = proj.s_m, t_s
        elif t_s - self._best_t >= cfg.blocked_s - 1e-9:  # ticks are sums of 0.1 s
            self.events.append(Infraction(t_s, BLOCKED, "route", ego.x_m, ego.y_m))
            return BLOCKED
        return None

    def _stop_lines(self, t_s: float, ego: EgoState) -> None:
        """Red lights and stop signs: crossings of the stop lines by the front bumper, all
        approaches at once."""
        cfg = self.config
        ap = self.approaches
        h = np.array([np.cos(ego.phi_rad), np.sin(ego.phi_rad)])
        front = np.array([ego.x_m, ego.y_m]) + self.front_m * h
        rel = front - ap.line_xy  # (A, 2)
        along = np.einsum("ak,ak->a", rel, ap.direction)
        lateral = ap.direction[:, 0] * rel[:, 1] - ap.direction[:, 1] * rel[:, 0]
        in_lane = (np.abs(lateral) < cfg.lane_half_m) & (ap.direction @ h > np.cos(np.pi / 4))
        in_zone = in_lane & (along >= -cfg.stop_zone_m) & (along <= 0.0)
        self._stopped |= in_zone & (abs(ego.v_mps) < cfg.stop_speed_mps)
        if self._prev_along is not None:
            crossed = in_lane & (self._prev_along < 0.0) & (along >= 0.0)
            light = self.cycle.states(t_s, ap.offset_s, ap.axis)
            for a in np.flatnonzero(crossed & (ap.control == LIGHT) & (light == RED)):
                self.events.append(Infraction(t_s, RED_LIGHT, f"light{tuple(int(v) for v in ap.node[a])}",
                                              ego.x_m, ego.y_m))
            for a in np.flatnonzero(crossed & (ap.control == STOP) & ~self._stopped):
                self.events.append(Infraction(t_s, STOP_SIGN, f"stop{tuple(int(v) for v in ap.node[a])}",
                                              ego.x_m, ego.y_m))
            self._stopped &= ~crossed
        self._prev_along = along


__all__ = ["BLOCKED", "COLLISION_LAYOUT", "COLLISION_PEDESTRIAN", "COLLISION_VEHICLE", "CONTACT_KINDS", "ENDS_ROUTE",
           "Infraction", "InfractionMonitor", "KINDS", "MonitorConfig", "PENALTY", "RED_LIGHT", "ROUTE_DEVIATION",
           "RouteScore", "STOP_SIGN", "count", "infraction_penalty", "route_score"]
