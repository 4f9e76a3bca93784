"""World on Rails' action values: a Bellman backup over a discretised ego state, the world on rails.

World on Rails (Chen et al., ICCV 2021) labels every logged frame with the values of all discrete
actions: the other vehicles move as logged (the world is "on rails": the ego's actions cannot
change it), so the ego's value can be computed offline by dynamic programming over its own
state alone, with the fitted ``EgoModel`` as the transition. ``bellman_backup`` does this for one
sample, in the ego frame at the sample's time t (``GridSpec``: +x forward, +y left, row 0 the
front edge, column 0 the left edge).

State grid: value cells of ``stride`` x ``stride`` input cells over a crop of the input grid,
``n_headings`` headings evenly spaced in [-max_heading_rad, max_heading_rad] and ``n_speeds``
speeds evenly spaced in [0, max_speed_mps]; ``S, K, Hv, Wv`` are their counts. A state's
position is the rear axle (the reference point of eq. 2). Actions: ``n_steer`` steering
commands evenly spaced in [-max_steer_cmd, max_steer_cmd] times the target speeds ``target_speeds_mps`` (0 brakes),
index ``a = i_steer * len(target_speeds_mps) + i_target``, the ``EgoModel`` convention.

Reward of a state ``s = (x, y, v, phi)``, in [0, 1], the same at every step:

    d, psi   = distance from (x, y) to the route polyline and the route's heading there
               (``observenet.eval.metrics.project_polyline``: the end segments extend to lines)
    r_lane   = max(0, 1 - d / lane_half_width_m) * max(0, cos(phi - psi))
    r_speed  = max(0, 1 - |v - ref_speed_mps| / ref_speed_mps)
    r(s)     = lane_weight * r_lane + (1 - lane_weight) * r_speed

It is additive so that standing still in the lane (r = lane_weight) is worth more than a
collision. A state is dead at step t when its body hits a logged vehicle's footprint of step t
or leaves the road; dead states are worth 0 from then on, the lowest value there is. The body
is ``n_body_circles`` equal circles along the car's axis that cover its rectangle (``VehicleLimits``
length_m, width_m, centre_offset_m) plus ``collision_margin_m``; an occupied input cell counts
as a disc of half a cell around its centre, so a circle hits when its centre lies closer than
``radius + resolution_m / 2`` to an occupied cell centre (a distance transform of the
footprints, looked up at the nearest cell). The body leaves the road when a circle reaches a
cell outside the road mask by the same rule (a distance transform of the off-road cells), so
the body's sides, not only its axis, keep to the road. Points outside the input grid are neither.

Backup over the T steps of the given footprints (``alive_t`` the not-dead mask):

    V_T(s)    = alive_T(s) * r(s)
    Q_t(s, a) = alive_t(s) * (r(s) + discount * V_{t+1}(f(s, a))),   V_t(s) = max_a Q_t(s, a)

``f`` is one ``EgoModel`` step of ``dt_s``; ``V_{t+1}`` is interpolated linearly in all four
dimensions (bilinear in position) and clamped at the grid's ends, so a successor beyond the grid
takes its edge value. The model is translation invariant, so the successor's offset in cells, its
speed and its heading depend only on (speed, heading, action): the model runs on S * K * A states
once per call, and each step is 16 gathers of the (S, K, Hv, Wv, A) successor values.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..dynamics import VehicleLimits
from ..eval.metrics import project_polyline
from ..perception import GridSpec
from .config import BackupConfig
from .ego_model import EgoModel


@dataclass(frozen=True)
class _ValueGrid:
    """Where the value cells lie: (row0, col0) input-cell offset of the crop, counts, cell size."""

    row0: int
    col0: int
    rows: int
    cols: int
    cell_m: float
    x_top_m: float  # front edge of the value grid, ego frame
    y_left_m: float  # left edge

    @staticmethod
    def of(spec: GridSpec, config: BackupConfig) -> _ValueGrid:
        n, st = spec.cells, int(config.stride)
        (r0, r1), (c0, c1) = config.rows or (0, n), config.cols or (0, n)
        for name, (a, b) in (("rows", (r0, r1)), ("cols", (c0, c1))):
            if not (0 <= a < b <= n) or (b - a) % st:
                raise ValueError(f"BackupConfig.{name} = {(a, b)} must lie in [0, {n}] and span a "
                                 f"multiple of stride {st} cells")
        res = spec.resolution_m
        return _ValueGrid(r0, c0, (r1 - r0) // st, (c1 - c0) // st, st * res,
                          spec.x_max_m - r0 * res, spec.y_max_m - c0 * res)

    def centres(self) -> np.ndarray:
        """(Hv, Wv, 2) cell centres, ego frame."""
        x = self.x_top_m - (np.arange(self.rows) + 0.5) * self.cell_m
        y = self.y_left_m - (np.arange(self.cols) + 0.5) * self.cell_m
        return np.stack(np.meshgrid(x, y, indexing="ij"), -1)


@dataclass(frozen=True)
class BackupDiagnostics:
    """How well the grid held one backup: alive_fraction (T + 1,) of the grid's states alive at
    each step; outside_fraction of the grid's successors beyond the value grid (they take edge
    values); heading_clamped_fraction of successors beyond the heading bins; speed_clamped_fraction
    above the top speed bin; ego_alive: the ego's own present state is alive."""

    alive_fraction: np.ndarray
    outside_fraction: float
    heading_clamped_fraction: float
    speed_clamped_fraction: float
    ego_alive: bool


@dataclass(frozen=True)
class BackupResult:
    """What ``bellman_backup`` returns (torch float32 unless said otherwise).

    values (T + 1, S, K, Hv, Wv): V_t; q (S, K, Hv, Wv, A): Q_0; q_ego (A,): Q_0 at the ego's
    own present state (origin, heading 0, its speed), computed there exactly, not interpolated;
    reward (S, K, Hv, Wv): r; alive (T + 1, K, Hv, Wv) bool; actions (A, 2) numpy
    ``[steer_cmd, target_speed_mps]``; speeds_mps (S,), headings_rad (K,) numpy; cell_xy_m
    (Hv, Wv, 2) numpy cell centres; diagnostics: ``BackupDiagnostics``.
    """

    values: torch.Tensor
    q: torch.Tensor
    q_ego: torch.Tensor
    reward: torch.Tensor
    alive: torch.Tensor
    actions: np.ndarray
    speeds_mps: np.ndarray
    headings_rad: np.ndarray
    cell_xy_m: np.ndarray
    diagnostics: BackupDiagnostics

    def nearest_state(self, x_m: float, y_m: float, v_mps: float, phi_rad: float) -> tuple[int, int, int, int]:
        """Indices (s, k, i, j) of the grid state nearest to the given one (for ``q[s, k, i, j]``)."""
        s = int(np.argmin(np.abs(self.speeds_mps - v_mps)))
        k = int(np.argmin(np.abs(self.headings_rad - phi_rad)))
        d = np.sum((self.cell_xy_m - (x_m, y_m)) ** 2, axis=-1)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        return s, k, int(i), int(j)


def body_circles(body: VehicleLimits, n: int, margin_m: float = 0.0) -> tuple[np.ndarray, float]:
    """``n`` equal circles along the body's axis covering its rectangle: (n, 2) centres in the
    body frame (rear axle origin, +x forward) and their radius (+ ``margin_m``). Each circle
    covers a 1/n slice of the length: radius = hypot(length / (2 n), width / 2)."""
    piece = body.length_m / n
    x = body.rear_m + piece * (np.arange(n) + 0.5)
    return np.stack([x, np.zeros(n)], -1), float(math.hypot(piece / 2, body.width_m / 2) + margin_m)


def _distance_to_nonzero(mask: np.ndarray, resolution_m: float) -> np.ndarray:
    """(H, W) float32: each cell centre's distance (m) to the nearest nonzero cell's centre, inf
    where there is none."""
    if not mask.any():
        return np.full(mask.shape, np.inf, np.float32)
    return cv2.distanceTransform((mask == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution_m


def alive_mask(xy_m: np.ndarray, phi_rad: np.ndarray, vehicles: np.ndarray, road: np.ndarray,
               spec: GridSpec, body: VehicleLimits, n_circles: int = BackupConfig.n_body_circles,
               margin_m: float = BackupConfig.collision_margin_m) -> np.ndarray:
    """(T + 1, ...) bool: the body at rear-axle positions ``xy_m`` (..., 2) and headings
    ``phi_rad`` (...) neither hits step t's footprints ``vehicles`` (T + 1, H, W) nor leaves the
    ``road`` (H, W) (the rule of the module docstring)."""
    offsets, radius = body_circles(body, n_circles, margin_m)
    phi = np.asarray(phi_rad, np.float64)[..., None]
    xy = np.asarray(xy_m, np.float64)[..., None, :]
    cx = xy[..., 0] + np.cos(phi) * offsets[:, 0] - np.sin(phi) * offsets[:, 1]
    cy = xy[..., 1] + np.sin(phi) * offsets[:, 0] + np.cos(phi) * offsets[:, 1]
    shape = cx.shape  # (..., n)
    rows, cols = spec.xy_to_cell(np.stack([cx.ravel(), cy.ravel()], -1))
    inside = spec.inside(rows, cols)
    r, c = np.where(inside, rows, 0), np.where(inside, cols, 0)
    res = spec.resolution_m
    dist = np.empty(vehicles.shape, np.float32)
    for t, occ in enumerate(vehicles):  # one distance transform per step
        dist[t] = _distance_to_nonzero(occ, res)
    hit = (dist[:, r, c] < radius + res / 2) & inside  # (T + 1, points)
    off_road = (_distance_to_nonzero(road == 0, res)[r, c] < radius + res / 2) & inside
    dead = (hit | off_road).reshape((len(vehicles),) + shape).any(-1)
    return ~dead


def route_reward(xy_m: np.ndarray, phi_rad: np.ndarray, v_mps: np.ndarray, route_xy_m: np.ndarray,
                 ref_speed_mps: float, lane_half_width_m: float, lane_weight: float) -> np.ndarray:
    """r of the module docstring for positions (..., 2), headings and speeds broadcast against
    them; ``route_xy_m`` (P, 2) the ego-frame route polyline. Returns the broadcast shape."""
    p = np.asarray(xy_m, np.float64)
    proj = project_polyline(route_xy_m, p.reshape(-1, 2))
    d = np.abs(proj["lateral_m"]).reshape(p.shape[:-1])
    psi = proj["heading_rad"].reshape(p.shape[:-1])
    r_lane = np.maximum(0.0, 1.0 - d / lane_half_width_m) * np.maximum(0.0, np.cos(np.asarray(phi_rad) - psi))
    r_speed = np.maximum(0.0, 1.0 - np.abs(np.asarray(v_mps) - ref_speed_mps) / ref_speed_mps)
    return lane_weight * r_lane + (1.0 - lane_weight) * r_speed


def _corners(fractional: list[torch.Tensor], dims: tuple[int, ...]):
    """Linear interpolation in a table of shape ``dims`` at broadcastable fractional indices (one
    tensor per dim, clamped to the table): the flat index of the lowest corner, and per dim the
    (lower, upper) weights and the flat offset of the upper corner (0 for a dim of one entry)."""
    strides = [int(np.prod(dims[d + 1:])) for d in range(len(dims))]
    base, weights, offsets = 0, [], []
    for f, n, stride in zip(fractional, dims, strides):
        f = f.clamp(0, n - 1)
        i0 = f.floor().clamp(max=max(n - 2, 0))
        w = f - i0
        base = base + i0.long() * stride
        weights.append((1 - w, w))
        offsets.append(stride if n > 1 else 0)
    return base, weights, offsets


def _interpolate(table: torch.Tensor, base: torch.Tensor, weights, offsets) -> torch.Tensor:
    """The table interpolated at the corners of ``_corners``: 2^dims gathers of the base's shape."""
    flat = table.reshape(-1)
    out = 0
    for corner in itertools.product((0, 1), repeat=len(offsets)):  # a fixed loop over corners
        w = 1
        for d, c in enumerate(corner):
            w = w * weights[d][c]
        out = out + flat[base + sum(o * c for o, c in zip(offsets, corner))] * w
    return out


def _weights(w: np.ndarray) -> torch.Tensor:
    """Per-plane weights (...) -> (P, 1, 1) float32, to scale (P, Hv, Wv) planes."""
    return torch.as_tensor(w.reshape(-1, 1, 1), dtype=torch.float32)


def _linear(f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fractional indices into n bins, clamped -> (lower index, upper index, upper weight)."""
    f = np.clip(f, 0, n - 1)
    i0 = np.minimum(np.floor(f), max(n - 2, 0))
    return i0.astype(np.int64), np.minimum(i0 + 1, n - 1).astype(np.int64), f - i0


class _SuccessorLookup:
    """V_{t+1} at the successors of all grid states, separably: the successor of state
    (s, k, i, j) under action a lies at speed index f_s[s, k, a], heading index f_k[s, k, a] and
    cell (i + d_r[s, k, a], j + d_c[s, k, a]), so the lookup mixes whole (speed, heading) planes
    and then shifts each plane by a constant sub-cell offset, rows then columns, edge-clamped.
    Same values as ``_interpolate`` with clamped fractional indices, with 8 gathers of planes."""

    def __init__(self, f_s: np.ndarray, f_k: np.ndarray, d_r: np.ndarray, d_c: np.ndarray,
                 dims: tuple[int, int, int, int]):
        S, K, Hv, Wv = dims
        A = f_s.shape[-1]
        self.dims, self.planes_count = dims, S * K * A
        s0, s1, ws = _linear(f_s, S)
        k0, k1, wk = _linear(f_k, K)
        self.planes = [(torch.as_tensor((sa * K + ka).reshape(-1)), _weights(w1 * w2))
                       for sa, w1 in ((s0, 1 - ws), (s1, ws)) for ka, w2 in ((k0, 1 - wk), (k1, wk))]

        def shift(d: np.ndarray, n: int):
            d = d.reshape(-1)
            d0 = np.floor(d)
            idx = np.arange(n)[None, :] + d0[:, None]  # (P, n) source index of each target index
            return [(torch.as_tensor(np.clip(idx + o, 0, n - 1).astype(np.int64)), _weights(w))
                    for o, w in ((0, 1 - (d - d0)), (1, d - d0))]

        self.rows, self.cols = shift(d_r, Hv), shift(d_c, Wv)

    def __call__(self, table: torch.Tensor) -> torch.Tensor:
        """table (S, K, Hv, Wv) -> (S, K, A, Hv, Wv)."""
        S, K, Hv, Wv = self.dims
        P = self.planes_count
        planes = table.reshape(S * K, Hv, Wv)
        g = sum(planes[idx] * w for idx, w in self.planes)  # (P, Hv, Wv)
        g = sum(g.gather(1, idx[:, :, None].expand(P, Hv, Wv)) * w for idx, w in self.rows)
        g = sum(g.gather(2, idx[:, None, :].expand(P, Hv, Wv)) * w for idx, w in self.cols)
        return g.reshape(S, K, P // (S * K), Hv, Wv)


def bellman_backup(vehicles, road, route_xy_m, ref_speed_mps: float, ego_speed_mps: float,
                   model: EgoModel, spec: GridSpec = GridSpec(), config: BackupConfig = BackupConfig(),
                   body: VehicleLimits = VehicleLimits()) -> BackupResult:
    """The action values of one sample by the backup of the module docstring.

    vehicles (T + 1, H, W): the other vehicles' footprints (nonzero: occupied) at t, t + dt_s,
    ..., t + T dt_s, in the ego frame at t, T >= 1; road (H, W): drivable (nonzero) cells;
    route_xy_m (P >= 2, 2): the route polyline in the ego frame at t; ref_speed_mps (> 0): the
    reference speed; ego_speed_mps: the ego's present speed (for ``q_ego``); model: the
    transition; body: the ego's rectangle. H, W are ``spec.shape``. Returns a ``BackupResult``.
    """
    vehicles = np.asarray(vehicles)
    road = np.asarray(road)
    route = np.asarray(route_xy_m, np.float64)
    if vehicles.ndim != 3 or vehicles.shape[1:] != spec.shape or len(vehicles) < 2:
        raise ValueError(f"vehicles must have shape (T + 1, {spec.cells}, {spec.cells}) with T >= 1, "
                         f"got {vehicles.shape}")
    if road.shape != spec.shape:
        raise ValueError(f"road must have shape {spec.shape}, got {road.shape}")
    if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2 or not np.all(np.isfinite(route)):
        raise ValueError(f"route_xy_m must be (P >= 2, 2) finite points, got shape {route.shape}")
    if np.sum(np.diff(route, axis=0) ** 2, -1).max() <= 1e-18:
        raise ValueError("route_xy_m has no segment of nonzero length")
    if not (math.isfinite(ref_speed_mps) and ref_speed_mps > 0):
        raise ValueError(f"ref_speed_mps must be a finite number > 0, got {ref_speed_mps!r}")
    if not (math.isfinite(ego_speed_mps) and ego_speed_mps >= 0):
        raise ValueError(f"ego_speed_mps must be a finite number >= 0, got {ego_speed_mps!r}")

    cfg = config
    grid = _ValueGrid.of(spec, cfg)
    speeds, headings, actions = cfg.speeds_mps, cfg.headings_rad, cfg.actions()
    S, K, A, Hv, Wv = len(speeds), len(headings), len(actions), grid.rows, grid.cols
    T = len(vehicles) - 1
    dims = (S, K, Hv, Wv)
    dspeed = speeds[1] - speeds[0]
    dheading = headings[1] - headings[0] if K > 1 else 1.0
    centres = grid.centres()

    # Reward and masks of the grid's states: (S, K, Hv, Wv) and (T + 1, K, Hv, Wv).
    reward = route_reward(centres[None, None], headings[None, :, None, None], speeds[:, None, None, None],
                          route, ref_speed_mps, cfg.lane_half_width_m, cfg.lane_weight)
    alive = alive_mask(np.broadcast_to(centres, (K, Hv, Wv, 2)), np.broadcast_to(headings[:, None, None], (K, Hv, Wv)),
                       vehicles, road, spec, body, cfg.n_body_circles, cfg.collision_margin_m)

    # Successors of states at the origin: (S, K, A, 4); translation invariance does the rest.
    z0 = np.zeros((S, K, A, 4))
    z0[..., 2] = speeds[:, None, None]
    z0[..., 3] = headings[None, :, None]
    with torch.no_grad():
        succ = model(torch.as_tensor(z0), torch.as_tensor(actions), cfg.dt_s).numpy()
    f_s = succ[..., 2] / dspeed
    f_k = (succ[..., 3] + cfg.max_heading_rad) / dheading
    f_r = -succ[..., 0] / grid.cell_m  # fractional-cell offset of the successor, rows along -x
    f_c = -succ[..., 1] / grid.cell_m
    lookup = _SuccessorLookup(f_s, f_k, f_r, f_c, dims)

    # Ego's own successors, in absolute fractional indices.
    ego = np.array([0.0, 0.0, float(ego_speed_mps), 0.0])
    with torch.no_grad():
        ego_next = model(torch.as_tensor(ego), torch.as_tensor(actions), cfg.dt_s).numpy()  # (A, 4)
    ego_frac = [torch.as_tensor(f, dtype=torch.float32) for f in (
        ego_next[:, 2] / dspeed, (ego_next[:, 3] + cfg.max_heading_rad) / dheading,
        (grid.x_top_m - ego_next[:, 0]) / grid.cell_m - 0.5, (grid.y_left_m - ego_next[:, 1]) / grid.cell_m - 0.5)]
    ego_corners = _corners(ego_frac, dims)
    ego_alive = bool(alive_mask(ego[:2], ego[3], vehicles[:1], road, spec, body, cfg.n_body_circles,
                                cfg.collision_margin_m)[0])
    ego_reward = float(route_reward(ego[:2], ego[3], ego[2], route, ref_speed_mps, cfg.lane_half_width_m,
                                    cfg.lane_weight))

    r_t = torch.as_tensor(reward, dtype=torch.float32)
    alive_t = torch.as_tensor(alive)
    values = torch.empty((T + 1,) + dims)
    values[T] = alive_t[T] * r_t
    for t in range(T - 1, -1, -1):  # the loop runs over the few backup steps
        nxt = lookup(values[t + 1])  # (S, K, A, Hv, Wv)
        q = alive_t[t][None, :, None] * (r_t[:, :, None] + cfg.discount * nxt)
        values[t] = q.amax(2)
    q = q.permute(0, 1, 3, 4, 2).contiguous()  # (S, K, Hv, Wv, A)
    q_ego = float(ego_alive) * (ego_reward + cfg.discount * _interpolate(values[1], *ego_corners))

    frac_r = f_r[..., None, None] + np.arange(Hv)[:, None]  # (S, K, A, Hv, 1)
    frac_c = f_c[..., None, None] + np.arange(Wv)[None, :]  # (S, K, A, 1, Wv)
    outside = (frac_r < -0.5) | (frac_r > Hv - 0.5) | (frac_c < -0.5) | (frac_c > Wv - 0.5)
    diagnostics = BackupDiagnostics(
        alive_fraction=alive.reshape(T + 1, -1).mean(-1), outside_fraction=float(outside.mean()),
        heading_clamped_fraction=float(np.mean(np.abs(succ[..., 3]) > cfg.max_heading_rad + 1e-9)),
        speed_clamped_fraction=float(np.mean(succ[..., 2] > speeds[-1] + 1e-9)), ego_alive=ego_alive)
    return BackupResult(values=values, q=q, q_ego=q_ego, reward=r_t, alive=alive_t, actions=actions,
                        speeds_mps=speeds, headings_rad=headings, cell_xy_m=centres, diagnostics=diagnostics)


__all__ = ["BackupConfig", "BackupDiagnostics", "BackupResult", "alive_mask", "bellman_backup", "body_circles",
           "route_reward"]
