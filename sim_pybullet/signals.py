"""Traffic control at the town's intersections: traffic lights with a fixed cycle and all-way
stop signs, and what a driver that may use them sees (``SignalAhead`` in the observation).

A light has two phases, one per road axis: the lanes along x (axis 0) are green from the start
of the cycle, the lanes along y (axis 1) half a cycle later; each phase is green, then yellow,
then red while an all-red clearance and the other phase run. Every intersection's cycle is
shifted by its own seeded offset (``Town.light_offset_s``). States are pure functions of time,
so they need no update and are the same for every driver of a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .route import Route
from .state import EgoState

NONE, LIGHT, STOP = 0, 1, 2  # junction control codes (Town.control, Approaches.control)
CONTROL_NAMES = ("none", "light", "stop")
GREEN, YELLOW, RED = 0, 1, 2  # light state codes
STATE_NAMES = ("green", "yellow", "red")


@dataclass(frozen=True)
class LightCycle:
    """Durations of one phase, s; the cycle is two phases: ``2 (green + yellow + all_red)``."""

    green_s: float = 20.0
    yellow_s: float = 3.0
    all_red_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("green_s", "yellow_s", "all_red_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LightCycle.{name} must be >= 0, got {getattr(self, name)}")
        if not self.green_s > 0:
            raise ValueError(f"LightCycle.green_s must be > 0, got {self.green_s}")

    @property
    def phase_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s

    @property
    def cycle_s(self) -> float:
        return 2.0 * self.phase_s

    def _tau(self, t_s: float, offset_s: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Time into each phase's own cycle, in [0, cycle_s)."""
        return np.mod(t_s + np.asarray(offset_s, float) - np.asarray(axis) * self.phase_s, self.cycle_s)

    def states(self, t_s: float, offset_s: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """(A,) GREEN / YELLOW / RED of the phases ``axis`` (A,) at lights with ``offset_s`` (A,)."""
        tau = self._tau(t_s, offset_s, axis)
        return np.where(tau < self.green_s, GREEN, np.where(tau < self.green_s + self.yellow_s, YELLOW, RED))

    def green_left_s(self, t_s: float, offset_s: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """(A,) the green time left of each phase, 0 where it is not green."""
        tau = self._tau(t_s, offset_s, axis)
        return np.where(tau < self.green_s, self.green_s - tau, 0.0)


@dataclass(frozen=True)
class SignalAhead:
    """The next stop line on the ego's route, as a driver that reads signs and lights sees it.

    kind: "light" or "stop"; state: "green" / "yellow" / "red" for a light, "stop" for a stop
    sign; distance_m: from the ego's front bumper to the stop line along the route (negative
    once past it); node: the intersection (i, j).
    """

    kind: str
    state: str
    distance_m: float
    node: tuple[int, int]


class RouteSignals:
    """The stop lines along one route, for the observation: ``ahead(t_s, ego)`` is the next one
    the ego's front bumper has not passed, or None after the last.

    stop_s_m: (K,) route arc lengths of the stop lines, increasing; approach: (K,) their
    ``Approaches`` rows; front_m: rear axle to front bumper of the ego.
    """

    def __init__(self, route: Route, stop_s_m: np.ndarray, approach: np.ndarray, approaches,
                 cycle: LightCycle, front_m: float):
        self.route = route
        self.stop_s_m = np.asarray(stop_s_m, float)
        self.approach = np.asarray(approach, int)
        self.approaches = approaches
        self.cycle = cycle
        self.front_m = front_m

    def ahead(self, t_s: float, ego: EgoState) -> SignalAhead | None:
        s_front = self.route.project(np.array([ego.x_m, ego.y_m])).s_m + self.front_m
        k = int(np.searchsorted(self.stop_s_m, s_front, side="right"))
        if k >= len(self.stop_s_m):
            return None
        a = self.approach[k]
        ap = self.approaches
        kind = CONTROL_NAMES[int(ap.control[a])]
        if ap.control[a] == LIGHT:
            state = STATE_NAMES[int(self.cycle.states(t_s, ap.offset_s[a:a + 1], ap.axis[a:a + 1])[0])]
        else:
            state = "stop"
        return SignalAhead(kind, state, float(self.stop_s_m[k] - s_front), (int(ap.node[a, 0]), int(ap.node[a, 1])))


def approach_states(approaches, cycle: LightCycle, t_s: float) -> np.ndarray:
    """(A,) each approach's light state; RED for stop signs (a stop is due) and GREEN for
    uncontrolled approaches."""
    light = cycle.states(t_s, approaches.offset_s, approaches.axis)
    return np.where(approaches.control == LIGHT, light, np.where(approaches.control == STOP, RED, GREEN))


__all__ = ["CONTROL_NAMES", "GREEN", "LIGHT", "LightCycle", "NONE", "RED", "RouteSignals", "STATE_NAMES", "STOP",
           "SignalAhead", "YELLOW", "approach_states"]
