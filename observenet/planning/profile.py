"""Speed profile of a planned path with TOPP-RA (``toppra``).

The path ``(N, 2)`` xy is parametrised by its arc length: ``s -> (x(s), y(s))``. TOPP-RA works
on a one-joint "robot" whose joint is the arc length itself, ``q(s) = s``, so the joint
velocity is the speed and the joint acceleration the longitudinal acceleration (a per-axis
limit on x and y would bound neither the speed nor the acceleration of the car). Constraints:

- speed ``v(s) <= min(v_max, v_cap(s), sqrt(a_lat_max / |kappa(s)|))``: the lateral
  acceleration ``v^2 |kappa|`` bound, as a path-position-varying velocity constraint
  (``toppra.constraint.JointVelocityConstraintVarying``); ``v_cap`` is optional, e.g. the
  planner's own speeds (plus a margin), so that the profile does not speed through where the
  planner chose to slow down;
- ``-max_decel <= dv/dt <= max_accel`` (``JointAccelerationConstraint``).

TOPP-RA checks the velocity bound at its gridpoints only, so each gridpoint takes the smallest
bound of the path vertices within one grid spacing of it: between two gridpoints ``v^2`` is
linear in s (constant acceleration), hence below the bound at every vertex in between.
``v_cap`` takes part only ahead of each gridpoint: it is the planner's intention, not a limit of
the car. A plan that speeds up from rest puts its low start speeds a few centimetres into the
path; a two-sided window would spread them over the whole first grid spacing, the profile would
hold the start speed, and a stopped car would never start again. Ahead-only, a cap rising as the
plan accelerates (``v^2`` linear in s) still bounds the interpolated speeds exactly.

The start speed is the current speed; the end speed is free (a receding-horizon plan does not
stop at its end), via the controllable set's final interval ``[0, v_bound(end)]``.

When TOPP-RA reports no solution (e.g. the car is already faster than a bend ahead allows
braking for) the fallback is a stated conservative profile: ramp at the acceleration limits
from the current speed to ``v_safe = min(v_max, min v_cap, sqrt(a_lat_max / max |kappa|))``
and hold it; ``Profile.feasible`` is False and ``Profile.fallback`` True, so callers can count
them. That profile may exceed the lateral bound while it brakes: nothing else can do better.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import toppra
import toppra.algorithm as ta
import toppra.constraint as tc

from sim_pybullet.route import Polyline

from ..dynamics import VehicleLimits
from .trajectory import Trajectory

# toppra logs a WARNING per infeasible start ("initial velocity is not controllable"); the
# profiler handles those cases itself and counts them as fallbacks, so only errors get through.
logging.getLogger("toppra").setLevel(logging.ERROR)

_MIN_SPEED_BOUND_MPS = 1e-2  # toppra needs a positive velocity bound everywhere


@dataclass(frozen=True)
class ProfileConfig:
    """max_speed_mps: None means the vehicle's limit. max_lat_accel_mps2: as the DWA's (0.4 g).
    n_gridpoints: TOPP-RA stages; 25 over a ~30 m plan is ~1.2 m, finer than the curvature of
    any path the vehicle can drive changes. min_segment_m: closer points are merged (a stopped
    plan repeats its last point)."""

    max_speed_mps: float | None = None
    max_lat_accel_mps2: float = 4.0
    n_gridpoints: int = 25
    min_segment_m: float = 1e-3
    solver: str = "seidel"  # toppra's fastest solver wrapper for linear constraints

    def __post_init__(self) -> None:
        if self.max_speed_mps is not None and not (math.isfinite(self.max_speed_mps) and self.max_speed_mps > 0):
            raise ValueError(f"ProfileConfig.max_speed_mps must be > 0 or None, got {self.max_speed_mps!r}")
        if not (math.isfinite(self.max_lat_accel_mps2) and self.max_lat_accel_mps2 > 0):
            raise ValueError(f"ProfileConfig.max_lat_accel_mps2 must be > 0, got {self.max_lat_accel_mps2!r}")
        if not (isinstance(self.n_gridpoints, int) and self.n_gridpoints >= 2):
            raise ValueError(f"ProfileConfig.n_gridpoints must be an integer >= 2, got {self.n_gridpoints!r}")


@dataclass(frozen=True)
class Profile:
    """A time-parametrised path, at its (merged) vertices.

    t_s, s_m, v_mps, kappa_1pm: (N,) time from the start, arc length, speed, curvature;
    a_mps2: (N,) acceleration over the segment starting at each vertex (last: 0);
    xy: (N, 2). feasible: TOPP-RA found a profile within all limits; fallback: the
    conservative profile was returned instead. message: toppra's return code or why not.
    """

    t_s: np.ndarray
    s_m: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    kappa_1pm: np.ndarray
    xy: np.ndarray
    feasible: bool
    fallback: bool
    message: str = ""

    def to_trajectory(self, frame: str = "ego") -> Trajectory:
        """States [x, y, v, phi] at the profile's times; phi is the path tangent (unwrapped)."""
        if len(self.xy) > 1:
            d = np.diff(self.xy, axis=0)
            heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
            phi = np.concatenate([heading, heading[-1:]])
        else:
            phi = np.zeros(1)
        return Trajectory(self.t_s, np.column_stack([self.xy, self.v_mps, phi]), None, frame)


def path_geometry(xy: np.ndarray, min_segment_m: float = 1e-3):
    """Merge near-duplicate points of the finite (N, 2) xy; return (xy (M, 2), s (M,),
    kappa (M,), keep (M,)): arc length, the turning angle per length at each vertex
    (endpoints copy their neighbour; unsmoothed, unlike ``Polyline.curvature``: TOPP-RA bounds
    the speed at every vertex) and the input index of each kept point."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0 or not np.all(np.isfinite(p)):
        raise ValueError("the path needs at least one point, all finite")
    keep = [0]
    for i in range(1, len(p)):  # merge against the last kept point, not the previous one
        if math.hypot(*(p[i] - p[keep[-1]])) > min_segment_m:
            keep.append(i)
    keep = np.asarray(keep)
    p = p[keep]
    if len(p) == 1:
        return p, np.zeros(1), np.zeros(1), keep
    line = Polyline(p)
    ds, s = line.segment_lengths, line.s
    kappa = np.zeros(len(p))
    if len(p) > 2:
        turn = (np.diff(line.heading[:-1]) + np.pi) % (2 * np.pi) - np.pi
        kappa[1:-1] = turn / (0.5 * (ds[:-1] + ds[1:]))
        kappa[0], kappa[-1] = kappa[1], kappa[-2]
    return p, s, kappa, keep


class _FreeEndTOPPRA(ta.TOPPRA):
    """TOPP-RA with a free end speed: ``compute_parameterization(sd_start, sd_end)`` fixes the
    end speed to ``sd_end``; here the final controllable interval is ``[0, sd_end_max]``."""

    def __init__(self, *args, sd_end_max: float, **kwargs):
        super().__init__(*args, **kwargs)
        self._sd_end_max = float(sd_end_max)

    def compute_controllable_sets(self, sdmin, sdmax):
        return super().compute_controllable_sets(0.0, self._sd_end_max)


class SpeedProfiler:
    """TOPP-RA speed profiles under the vehicle's limits (see the module docstring)."""

    def __init__(self, config: ProfileConfig | None = None, limits: VehicleLimits | None = None):
        self.config = config or ProfileConfig()
        self.limits = limits or VehicleLimits()

    @property
    def v_max_mps(self) -> float:
        c = self.config.max_speed_mps
        return self.limits.max_speed_mps if c is None else min(c, self.limits.max_speed_mps)

    def vertex_speed_bound(self, kappa: np.ndarray) -> np.ndarray:
        """(M,) the car's speed bound at each vertex: v_max and the lateral-acceleration bound
        (a planner's cap is applied apart from it, see the module docstring)."""
        with np.errstate(divide="ignore"):
            lat = np.sqrt(self.config.max_lat_accel_mps2 / np.abs(kappa))
        return np.maximum(np.minimum(self.v_max_mps, lat), _MIN_SPEED_BOUND_MPS)

    def profile(self, xy: np.ndarray, v0_mps: float, v_cap_mps: np.ndarray | None = None) -> Profile:
        """Time-parametrise the (N, 2) path from the speed ``v0_mps``.

        v_cap_mps: optional (N,) speed cap at the path's points (e.g. the planned speeds plus a
        margin), applied with v_max and the lateral-acceleration bound.
        """
        cfg = self.config
        pts_in = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        finite = np.all(np.isfinite(pts_in), axis=1)
        cap_in = None
        if v_cap_mps is not None:
            cap_in = np.asarray(v_cap_mps, dtype=np.float64).reshape(-1)
            if cap_in.shape != (len(pts_in),):
                raise ValueError(f"v_cap_mps must have shape ({len(pts_in)},), got {cap_in.shape}")
            cap_in = np.nan_to_num(cap_in[finite], nan=self.v_max_mps)
        pts, s, kappa, keep = path_geometry(pts_in[finite], cfg.min_segment_m)
        v_cap = None
        if cap_in is not None:  # a merged vertex takes the smallest cap of the points it merges
            v_cap = np.minimum.reduceat(cap_in, keep)
        v0 = float(max(0.0, v0_mps))
        if len(pts) < 2 or s[-1] < 10 * cfg.min_segment_m:
            # A plan that does not move (a stop): one vertex, at the current speed.
            z = np.zeros(1)
            return Profile(z, z, np.full(1, v0), z, z, pts[:1], True, False,
                           "path shorter than 10 min_segment_m: nothing to profile")
        bound = self.vertex_speed_bound(kappa)
        cap = None if v_cap is None else np.maximum(v_cap, _MIN_SPEED_BOUND_MPS)
        try:
            grid, sd = self._toppra(s, bound, v0, cap)
        except _Infeasible as exc:
            v = self._fallback_speeds(s, kappa, v_cap, v0)
            return self._finish(pts, s, kappa, v, False, True, str(exc))
        message = "Ok"
        # Constant acceleration between gridpoints: v^2 is linear in s there.
        v = np.sqrt(np.maximum(np.interp(s, grid, sd ** 2), 0.0))
        return self._finish(pts, s, kappa, v, True, False, message)

    # -- internals --------------------------------------------------------------------------
    def _toppra(self, s: np.ndarray, bound: np.ndarray, v0: float,
                cap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(gridpoints, speeds at them) or ``_Infeasible``. bound: (M,) the car's speed bound
        at the vertices; cap: (M,) the optional planner cap (module docstring)."""
        cfg, lim = self.config, self.limits
        length = float(s[-1])
        grid = np.linspace(0.0, length, cfg.n_gridpoints)
        h = grid[1] - grid[0]
        # Smallest vertex bound within one grid spacing of each gridpoint (module docstring).
        offset = s[None, :] - grid[:, None]
        near = np.abs(offset) <= h * (1 + 1e-9)
        g_bound = np.minimum(np.where(near, bound[None, :], np.inf).min(axis=1), np.interp(grid, s, bound))
        if cap is not None:  # the cap: ahead of each gridpoint only
            ahead = (offset >= -1e-9) & (offset <= h * (1 + 1e-9))
            g_bound = np.minimum(g_bound, np.minimum(np.where(ahead, cap[None, :], np.inf).min(axis=1),
                                                     np.interp(grid, s, cap)))
        if v0 > g_bound[0] * (1 + 1e-6):
            raise _Infeasible(f"start speed {v0:.3f} m/s above the bound {g_bound[0]:.3f} m/s at the start")
        path = toppra.SplineInterpolator([0.0, length], [[0.0], [length]])  # q(s) = s

        def vlim(s_query):
            v = float(np.interp(s_query, grid, g_bound))
            return np.array([[-v, v]])

        constraints = [tc.JointVelocityConstraintVarying(vlim),
                       tc.JointAccelerationConstraint(np.array([[-lim.max_decel_mps2, lim.max_accel_mps2]]))]
        algo = _FreeEndTOPPRA(constraints, path, gridpoints=grid, solver_wrapper=cfg.solver,
                              sd_end_max=float(g_bound[-1]))
        _, sd_vec, _ = algo.compute_parameterization(v0, 0.0)
        code = algo.problem_data.return_code
        if code != ta.ParameterizationReturnCode.Ok or sd_vec is None or not np.all(np.isfinite(sd_vec)):
            raise _Infeasible(f"toppra: {code}")
        return grid, np.asarray(sd_vec, dtype=np.float64)

    def _fallback_speeds(self, s, kappa, v_cap, v0) -> np.ndarray:
        lim = self.limits
        k_max = float(np.max(np.abs(kappa)))
        v_safe = min(self.v_max_mps, math.sqrt(self.config.max_lat_accel_mps2 / k_max) if k_max > 0 else np.inf)
        if v_cap is not None:
            v_safe = min(v_safe, float(np.min(v_cap)))
        v_safe = max(v_safe, _MIN_SPEED_BOUND_MPS)
        if v0 >= v_safe:
            v2 = np.maximum(v0 ** 2 - 2 * lim.max_decel_mps2 * s, v_safe ** 2)
        else:
            v2 = np.minimum(v0 ** 2 + 2 * lim.max_accel_mps2 * s, v_safe ** 2)
        return np.sqrt(v2)

    @staticmethod
    def _finish(pts, s, kappa, v, feasible, fallback, message) -> Profile:
        ds = np.diff(s)
        v_sum = v[:-1] + v[1:]
        # Constant acceleration per segment: dt = 2 ds / (v_a + v_b), a = (v_b^2 - v_a^2) / (2 ds).
        dt = 2.0 * ds / np.maximum(v_sum, 1e-9)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        a = np.concatenate([(v[1:] ** 2 - v[:-1] ** 2) / (2.0 * ds), [0.0]])
        return Profile(t, s, v, a, kappa, pts, bool(feasible), bool(fallback), message)


class _Infeasible(Exception):
    pass


def profile_path(xy: np.ndarray, v0_mps: float, *, v_cap_mps: np.ndarray | None = None,
                 config: ProfileConfig | None = None, limits: VehicleLimits | None = None) -> Profile:
    """``SpeedProfiler(config, limits).profile(xy, v0_mps, v_cap_mps)``."""
    return SpeedProfiler(config, limits).profile(xy, v0_mps, v_cap_mps)
