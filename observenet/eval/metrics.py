"""Closed-loop metrics of one episode (paper Sec. V, eqs. 9-11), pure numpy functions of an
:class:`sim_pybullet.runner.EpisodeLog`.

Conventions: T control ticks, M other vehicles, N route points; SI units; angles in rad.
``series`` gives per-tick (T,) arrays (Fig. 8), ``episode_metrics`` the episode-level scalars
(``METRIC_KEYS``, the columns of episodes.csv).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.polynomial import polynomial as P

from sim_pybullet.infractions import KINDS as INFRACTION_KINDS
from sim_pybullet.infractions import route_score
from sim_pybullet.route import wrap_angle
from sim_pybullet.runner import EpisodeLog
from sim_pybullet.vehicle import VehicleParams

_DEFAULT_PARAMS = VehicleParams()
DEFAULT_WHEELBASE_M = _DEFAULT_PARAMS.wheelbase_m  # 2.6 m: the ego's (and traffic's) default car
# TTC disc radius: the half-width of the body box (1.16 m), i.e. the disc inscribed across the
# car. Two such discs touch at 2.32 m centre distance, well inside the 3.5 m lane width, so cars
# passing in adjacent lanes (overtake, oncoming traffic) never read as closing to contact; the
# circumscribed disc (2.53 m, touching at 5.06 m) would give TTC 0 on every lane-adjacent pass.
# The price: along the car's length the disc is short of the body (2.25 m), so for head-on or
# rear-end approaches the TTC is optimistic by (4.5 - 2.32) m / closing speed. min_gap_m, taken
# from the real collision shapes, covers that case.
DEFAULT_TTC_RADIUS_M = _DEFAULT_PARAMS.width_m / 2.0
# The state is the rear axle; the disc sits on the body centre, this far ahead of it.
DEFAULT_CENTRE_OFFSET_M = _DEFAULT_PARAMS.centre_offset_m

METRIC_KEYS = ("collisions", "static_collisions", "e_ct_m", "e_phi_rad", "e_heading_rad",
               "e_a_mps2", "e_delta_rad", "completion_pct", "route_completed", "min_gap_m", "min_ttc_s",
               "nmpc_fallbacks", "planner_fallbacks", "profile_fallbacks",
               "passes_completed", "passes_aborted",
               "tick_ms_median", "tick_ms_p95")
SERIES_KEYS = ("e_ct", "e_phi", "e_a", "e_delta")
FALLBACK_KEYS = ("nmpc_fallbacks", "planner_fallbacks", "profile_fallbacks")
PASS_KEYS = ("passes_completed", "passes_aborted")  # the pass decision's (observenet.planning.overtake)
# The town's columns (``town_metrics``): the infraction counts per kind of
# ``sim_pybullet.infractions.KINDS``, the leaderboard's route completion R in [0, 1], the
# infraction penalty P and the driving score R * P.
TOWN_KEYS = INFRACTION_KINDS + ("route_completion", "infraction_penalty", "driving_score")

# Projection works on (ticks x segments) arrays; blocks of ticks bound their memory (~16 MB per
# (B, S, 2) array) for long episodes on long routes without a per-tick Python loop.
_BLOCK_ELEMENTS = 1_000_000


def _clean_route(route_xy: np.ndarray) -> np.ndarray:
    """Route points (N, 2) without repeated consecutive points (zero-length segments)."""
    pts = np.asarray(route_xy, dtype=float).reshape(-1, 2)
    if len(pts) > 1:
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
        pts = pts[keep]
    if len(pts) < 2:
        raise ValueError(f"route_xy needs at least 2 distinct points, got {len(pts)}")
    return pts


def project_polyline(route_xy: np.ndarray, xy_m: np.ndarray) -> dict[str, np.ndarray]:
    """Closest points of many points (T, 2) on the polyline ``route_xy`` (N, 2).

    Returns (T,) arrays: ``lateral_m`` signed distance (positive when the point is left of the
    route direction), ``s_m`` arc length of the closest point, ``heading_rad`` route heading
    there. The first and last segments are extended to lines, so a point before the start or past
    the end gets its offset from the extended route rather than a distance to the end point whose
    side is undefined. At an interior vertex (the closest point of points outside a corner) the
    side and heading are those of the corner's bisector, since the two segments disagree there.
    """
    pts = _clean_route(route_xy)
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    a, ab = pts[:-1], np.diff(pts, axis=0)  # (S, 2)
    seg_len = np.hypot(ab[:, 0], ab[:, 1])
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])
    h_seg = np.arctan2(ab[:, 1], ab[:, 0])
    n_seg = np.stack([-np.sin(h_seg), np.cos(h_seg)], 1)  # left normals (S, 2)
    S = len(ab)
    lo = np.zeros(S)
    hi = np.ones(S)
    lo[0], hi[-1] = -np.inf, np.inf  # extend the end segments
    out = {k: np.empty(len(xy)) for k in ("lateral_m", "s_m", "heading_rad")}
    block = max(1, _BLOCK_ELEMENTS // S)
    for b in range(0, len(xy), block):  # blocks of ticks, not ticks
        q = xy[b:b + block]
        rel = q[:, None, :] - a[None]  # (B, S, 2)
        t = np.clip(np.einsum("bsk,sk->bs", rel, ab) / seg_len**2, lo, hi)
        d = rel - t[..., None] * ab  # closest point -> query point
        d2 = np.einsum("bsk,bsk->bs", d, d)
        i = np.argmin(d2, axis=1)
        rows = np.arange(len(q))
        ti, di = t[rows, i], d[rows, i]
        # Side and heading: the segment's, or the bisector's at an interior vertex.
        at_start = (ti <= 0.0) & (i > 0)
        at_end = (ti >= 1.0) & (i < S - 1)
        j = np.where(at_start, i - 1, np.where(at_end, i + 1, i))  # the other segment at a vertex
        normal = n_seg[i] + np.where((at_start | at_end)[:, None], n_seg[j], 0.0)
        heading = np.where(at_start | at_end, h_seg[i] + wrap_angle(h_seg[j] - h_seg[i]) / 2, h_seg[i])
        side = np.sign(np.einsum("bk,bk->b", di, normal))
        out["lateral_m"][b:b + block] = side * np.sqrt(d2[rows, i])
        out["s_m"][b:b + block] = s0[i] + ti * seg_len[i]
        out["heading_rad"][b:b + block] = heading
    return out


def polynomial_cross_track(ref_xy_ego_m: np.ndarray, degree: int = 3) -> np.ndarray:
    """Eq. 9, ``e_ct = g(x) - y``, with the reference route given in the ego frame.

    ref_xy_ego_m: (..., K, 2) reference points in the ego's frame (ego at the origin, x forward,
    y left), K > degree. ``g`` is the least-squares polynomial y = g(x) of the points
    (numpy.polynomial, fitted for all leading indices at once). Returns (...,) with the shared
    sign convention, positive when the ego is left of the route: in the ego frame the ego is at
    (0, 0), so the paper's ``g(0) - 0`` is positive when the route is left of the ego; we return
    its negative, ``y - g(x) = -g(0)``, to agree with the polyline form.
    Along the ego's y axis, not the route normal: with heading error e_h it reads
    ``lateral / cos(e_h)`` on a straight route (exactly eq. 9's definition).
    """
    ref = np.asarray(ref_xy_ego_m, dtype=float)
    x, y = ref[..., 0], ref[..., 1]
    # Scale x to [-1, 1] per fit: the Vandermonde matrix of metre-valued x is badly conditioned;
    # g(0) (the constant coefficient) does not depend on the scale.
    scale = np.maximum(np.max(np.abs(x), axis=-1, keepdims=True), 1e-9)
    V = P.polyvander(x / scale, degree)  # (..., K, degree + 1)
    # pinv: the minimum-norm solution still exists when clipped windows repeat points.
    coef = np.linalg.pinv(V) @ y[..., None]  # (..., degree + 1, 1)
    return -coef[..., 0, 0]


def _polynomial_series(route_xy: np.ndarray, ego: np.ndarray, s_m: np.ndarray, degree: int,
                       window_m: tuple[float, float], n_samples: int) -> np.ndarray:
    """Eq. 9 per tick: fit ``g`` to the route from ``window_m[0]`` behind to ``window_m[1]``
    ahead of each tick's projection (resampled at ``n_samples`` arc lengths, so every tick fits
    the same number of points whatever the route's spacing), in that tick's ego frame. (T,)."""
    pts = _clean_route(route_xy)
    s0 = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    offsets = np.linspace(-window_m[0], window_m[1], n_samples)
    s = np.clip(s_m[:, None] + offsets, 0.0, s0[-1])  # (T, K), clipped at the route's ends
    rx = np.interp(s, s0, pts[:, 0]) - ego[:, 0, None]
    ry = np.interp(s, s0, pts[:, 1]) - ego[:, 1, None]
    c, sn = np.cos(ego[:, 3, None]), np.sin(ego[:, 3, None])
    ref_ego = np.stack([c * rx + sn * ry, -sn * rx + c * ry], -1)  # world -> ego frame
    return polynomial_cross_track(ref_ego, degree)


def series(log: EpisodeLog, wheelbase_m: float = DEFAULT_WHEELBASE_M, *,
           cross_track: str = "polyline", poly_degree: int = 3,
           poly_window_m: tuple[float, float] = (5.0, 15.0),
           poly_samples: int = 41) -> dict[str, np.ndarray]:
    """Per-tick errors, each (T,) aligned with ``log.t_s``.

    e_ct: signed cross-track error (m, positive when the ego is left of the route); with
    ``cross_track="polyline"`` the signed distance to ``log.route_xy``, with ``"polynomial"``
    eq. 9 on a polynomial fit of the route in the ego frame (``polynomial_cross_track``).
    e_heading: wrap(phi - phi_d), phi_d the route heading at the projection (rad).
    e_phi: eq. 10, e_heading + v / L * delta_cmd (signed; the added term is the bicycle yaw
    rate, rad/s, summed as the paper writes it).
    e_a: |a^t - a^{t-1}| with a^t = (v_cmd^t - v^t) / dt the commanded acceleration (m/s^2);
    e_delta: |delta_cmd^t - delta_cmd^{t-1}| (rad); both eq. 11, with 0 at the first tick.
    """
    if cross_track not in ("polyline", "polynomial"):
        raise ValueError(f"cross_track must be 'polyline' or 'polynomial', got {cross_track!r}")
    arr = log.arrays()
    ego, cmd = arr["ego"], arr["command"]  # (T, 5) [x, y, v, phi, yaw_rate], (T, 2) [v, delta]
    T = len(ego)
    if T == 0:
        return {k: np.zeros(0) for k in (*SERIES_KEYS, "e_heading")}
    proj = project_polyline(log.route_xy, ego[:, :2])
    if cross_track == "polyline":
        e_ct = proj["lateral_m"]
    else:
        e_ct = _polynomial_series(log.route_xy, ego, proj["s_m"], poly_degree, poly_window_m,
                                  poly_samples)
    e_heading = wrap_angle(ego[:, 3] - proj["heading_rad"])
    e_phi = e_heading + ego[:, 2] / wheelbase_m * cmd[:, 1]
    accel = (cmd[:, 0] - ego[:, 2]) / log.dt_s
    # prepend the first value so the first difference is 0 and the series stays aligned with t_s
    e_a = np.abs(np.diff(accel, prepend=accel[:1]))
    e_delta = np.abs(np.diff(cmd[:, 1], prepend=cmd[:1, 1]))
    return {"e_ct": e_ct, "e_phi": e_phi, "e_a": e_a, "e_delta": e_delta, "e_heading": e_heading}


def time_to_collision_s(ego: np.ndarray, agents: np.ndarray, *,
                        radius_m: float = DEFAULT_TTC_RADIUS_M,
                        centre_offset_m: float = DEFAULT_CENTRE_OFFSET_M) -> np.ndarray:
    """Constant-velocity disc TTC of the ego against each agent at each tick, (T, M).

    ego: (T, 5) [x, y, v, phi, yaw_rate]; agents: (T, M, 4) [x, y, phi, v], both rear-axle
    states. Every vehicle is a disc of ``radius_m`` on its body centre (``centre_offset_m`` ahead
    of the rear axle) moving at v along phi. Entry: the time until the discs touch, 0 if they
    already overlap, inf if they are not closing or will pass without touching.
    """
    ego = np.asarray(ego, dtype=float).reshape(-1, 5)
    agents = np.asarray(agents, dtype=float)
    if agents.ndim != 3:  # (T, M*4) or empty: reshape explicitly, -1 is ambiguous for size 0
        agents = agents.reshape(len(ego), agents.size // max(4 * len(ego), 1), 4)

    def centre_and_velocity(x, y, phi, v):
        c, s = np.cos(phi), np.sin(phi)
        return np.stack([x + centre_offset_m * c, y + centre_offset_m * s], -1), \
            np.stack([v * c, v * s], -1)

    pe, ve = centre_and_velocity(ego[:, 0], ego[:, 1], ego[:, 3], ego[:, 2])  # (T, 2)
    pa, va = centre_and_velocity(agents[..., 0], agents[..., 1], agents[..., 2], agents[..., 3])
    p = pa - pe[:, None]  # relative position and velocity of each agent, (T, M, 2)
    w = va - ve[:, None]
    R = 2.0 * radius_m
    pp, pw, ww = (p * p).sum(-1), (p * w).sum(-1), (w * w).sum(-1)
    # |p + w t| = R  <=>  ww t^2 + 2 pw t + (pp - R^2) = 0; the first root is the touch time.
    disc = pw**2 - ww * (pp - R**2)
    closing = (pw < 0) & (disc >= 0) & (ww > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-pw - np.sqrt(np.maximum(disc, 0.0))) / ww
    ttc = np.where(closing, np.maximum(t, 0.0), np.inf)
    return np.where(pp <= R**2, 0.0, ttc)


def min_time_to_collision_s(log: EpisodeLog, *, radius_m: float = DEFAULT_TTC_RADIUS_M,
                            centre_offset_m: float = DEFAULT_CENTRE_OFFSET_M) -> float:
    """Minimum over ticks and agents of ``time_to_collision_s``; inf with no ticks or agents."""
    arr = log.arrays()
    ttc = time_to_collision_s(arr["ego"], arr["agents"], radius_m=radius_m,
                              centre_offset_m=centre_offset_m)
    return float(ttc.min()) if ttc.size else float("inf")


def _mean_abs(x: np.ndarray) -> float:
    """Mean of |x|; nan for no samples (an empty episode has no error, not a zero error)."""
    return float(np.mean(np.abs(x))) if len(x) else float("nan")


def episode_metrics(log: EpisodeLog, stats: Mapping[str, float] | None = None, *,
                    wheelbase_m: float = DEFAULT_WHEELBASE_M, cross_track: str = "polyline",
                    radius_m: float = DEFAULT_TTC_RADIUS_M,
                    centre_offset_m: float = DEFAULT_CENTRE_OFFSET_M,
                    **series_kw) -> dict[str, float | int | bool]:
    """Every key of ``METRIC_KEYS`` for one episode.

    Error metrics are means of absolute values over ticks; e_a and e_delta average the T-1
    differences (the padded 0 of the first tick is not a sample). Means are nan for an episode
    too short to have samples; tick_ms_* are nan without ticks. ``stats``: the driver's counters
    (``FALLBACK_KEYS`` and ``PASS_KEYS``; 0 when absent). Extra keywords go to ``series``.
    """
    ser = series(log, wheelbase_m, cross_track=cross_track, **series_kw)
    stats = stats or {}
    tick_ms = np.asarray(log.tick_s, dtype=float) * 1e3
    out: dict[str, float | int | bool] = {
        "collisions": int(log.collisions),
        "static_collisions": int(log.static_collisions),  # barriers, buildings, parked cars
        "e_ct_m": _mean_abs(ser["e_ct"]),
        "e_phi_rad": _mean_abs(ser["e_phi"]),
        "e_heading_rad": _mean_abs(ser["e_heading"]),
        "e_a_mps2": _mean_abs(ser["e_a"][1:]),
        "e_delta_rad": _mean_abs(ser["e_delta"][1:]),
        "completion_pct": 100.0 * float(log.completion),
        "route_completed": log.end_reason == "route_completed",
        "min_gap_m": float(log.min_gap_m),
        "min_ttc_s": min_time_to_collision_s(log, radius_m=radius_m, centre_offset_m=centre_offset_m),
        **{k: int(stats.get(k, 0)) for k in FALLBACK_KEYS + PASS_KEYS},
        "tick_ms_median": float(np.median(tick_ms)) if tick_ms.size else float("nan"),
        "tick_ms_p95": float(np.percentile(tick_ms, 95)) if tick_ms.size else float("nan"),
    }
    return {k: out[k] for k in METRIC_KEYS}


def town_metrics(log: EpisodeLog) -> dict[str, float | int]:
    """Every key of ``TOWN_KEYS`` for one town episode: its events (``log.infractions``)
    counted per kind and scored as the leaderboard scores a route (``infractions.route_score``)."""
    score = route_score(float(log.completion), log.infractions)
    return {**{k: int(score.counts[k]) for k in INFRACTION_KINDS}, "route_completion": score.completion,
            "infraction_penalty": score.infraction_penalty, "driving_score": score.driving_score}


__all__ = ["METRIC_KEYS", "SERIES_KEYS", "TOWN_KEYS", "town_metrics", "FALLBACK_KEYS", "PASS_KEYS", "DEFAULT_WHEELBASE_M",
           "DEFAULT_TTC_RADIUS_M", "DEFAULT_CENTRE_OFFSET_M", "project_polyline",
           "polynomial_cross_track", "series", "time_to_collision_s", "min_time_to_collision_s",
           "episode_metrics"]
