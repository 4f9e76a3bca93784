"""Top-view PNG of one episode: roads, scenery, the reference route, every vehicle's trace,
footprints and lidar hits at a few instants, and the contacts; below it, a close-up of the
critical moment (the first contact, else the closest approach).

Drawn on a bare ``matplotlib.figure.Figure`` with the Agg canvas: no pyplot, no screen, and
the process-wide backend is left alone. ``draw_scene`` (a layout on given axes) and
``view_bounds`` (axis limits around a route and traces) serve other top views too, e.g. the
evaluation's trajectory plot (observenet.eval.report_trajectories).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from .layout import Layout
from .runner import EpisodeLog
from .vehicle import VehicleParams

GROUND = "#eef0e8"
ROAD, ROAD_EDGE, LANE, DIVIDER = "#c9c9c9", "#8d8d8d", "#ffffff", "#e8c547"
BOX_STYLE = {  # kind -> (face, edge, legend label)
    "building": ("#dccbaa", "#9c8763", "building"),
    "barrier": ("#5c5c5c", "#2f2f2f", "barrier"),
    "parked_car": ("#9aaecb", "#4e6480", "parked car"),
}
OTHER_BOX = ("#bbbbbb", "#777777", "other")
ROUTE = "#2e9d3a"
EGO = "#1f5fbf"
AGENTS = ("#e07b00", "#8e44ad", "#2b8a3e", "#a61e4d", "#7f6000", "#495057", "#5c940d")
CONTACT = "#d62728"
LIDAR_ZOOM = "#212529"  # lidar hits in the close-up
SNAPS = ("#1098ad", "#f06595", "#74b816", "#4263eb", "#fab005")  # lidar hits per instant
N_INSTANTS = 3  # lidar snapshots / footprints shown in the overview
MARGIN_M = 12.0
GROUND_Z_M = 0.15  # lidar hits below this are the ground: left out
ZOOM_W_M, ZOOM_H_M = 60.0, 26.0


def _centre(params: VehicleParams, x: float, y: float, phi: float) -> np.ndarray:
    return np.array([x + params.centre_offset_m * np.cos(phi), y + params.centre_offset_m * np.sin(phi)])


def _contact_points(log: EpisodeLog, t: np.ndarray) -> list[tuple[np.ndarray, str, int]]:
    """(xy, label, tick index) per contact."""
    out = []
    if not len(t):
        return out
    for c in log.contacts:
        k = int(np.clip(np.searchsorted(t, c.t_s - 1e-9), 0, len(t) - 1))
        out.append((np.array([c.x_m, c.y_m]), f"{c.name} t={c.t_s:.1f} s", k))
    return out


def draw_scene(ax, layout: Layout, route_xy: np.ndarray) -> set[str]:
    """Draw ``layout`` on the matplotlib axes ``ax``: the ground, the roads with their dashed lane
    centres and centre divider, the boxes (buildings, barriers, parked cars) and, when it has
    points, the route ``route_xy`` (N, 2). Returns the box kinds drawn (for a legend)."""
    ax.set_facecolor(GROUND)
    for road in layout.roads:
        ax.add_patch(Polygon(road.polygon(), closed=True, fc=ROAD, ec=ROAD_EDGE, lw=0.8, zorder=1))
    for road in layout.roads:
        ends = np.array([0.0, road.length_m])
        lanes = list(range(road.lanes_per_direction)) + [-(i + 1) for i in range(road.lanes_per_direction)]
        for lane in lanes:
            xy = road.point(ends, road.lane_offset_m(lane))
            ax.plot(xy[:, 0], xy[:, 1], color=LANE, lw=0.9, ls=(0, (6, 6)), zorder=2)
        xy = road.point(ends, 0.0)
        ax.plot(xy[:, 0], xy[:, 1], color=DIVIDER, lw=0.9, zorder=2)
    kinds = set()
    for box in layout.boxes:
        fc, ec, _ = BOX_STYLE.get(box.kind, OTHER_BOX)
        kinds.add(box.kind)
        ax.add_patch(Polygon(box.corners(), closed=True, fc=fc, ec=ec, lw=0.6, zorder=3))
    if len(route_xy):
        ax.plot(route_xy[:, 0], route_xy[:, 1], color=ROUTE, lw=2.2, alpha=0.55, zorder=4,
                solid_capstyle="round")
    return kinds


def _draw_traces(ax, ego: np.ndarray, agents: np.ndarray, lw: float = 1.8) -> None:
    if len(ego):
        ax.plot(ego[:, 0], ego[:, 1], color=EGO, lw=lw, zorder=6)
        ax.plot(*ego[0, :2], "o", color=EGO, ms=4, zorder=6)
    for j in range(agents.shape[1]):
        col = AGENTS[j % len(AGENTS)]
        ax.plot(agents[:, j, 0], agents[:, j, 1], color=col, lw=lw * 0.85, zorder=6)
        if len(agents):
            ax.plot(*agents[0, j, :2], "o", color=col, ms=3.5, zorder=6)


def _draw_footprints(ax, params: VehicleParams, ego: np.ndarray, agents: np.ndarray, k: int, *,
                     alpha: float = 0.35, ls: str = "-", lw: float = 1.0) -> None:
    ax.add_patch(Polygon(params.footprint(*ego[k, [0, 1, 3]]), closed=True, fc=EGO, ec=EGO,
                         alpha=alpha, lw=lw, ls=ls, zorder=7))
    ax.add_patch(Polygon(params.footprint(*ego[k, [0, 1, 3]]), closed=True, fill=False, ec=EGO,
                         lw=lw, ls=ls, zorder=7))
    for j in range(agents.shape[1]):
        col = AGENTS[j % len(AGENTS)]
        fp = params.footprint(*agents[k, j, :3])
        ax.add_patch(Polygon(fp, closed=True, fc=col, ec=col, alpha=alpha, lw=lw, zorder=7))
        ax.add_patch(Polygon(fp, closed=True, fill=False, ec=col, lw=lw, ls=ls, zorder=7))


def _lidar_xy(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points).reshape(-1, 3)
    return points[points[:, 2] > GROUND_Z_M, :2]


def _pick_snapshots(log: EpisodeLog, duration_s: float) -> list[int]:
    """Indices of up to N_INSTANTS lidar snapshots spread over the episode, the last one
    nearest its end."""
    if not log.lidar_snapshots:
        return []
    ts = np.array([s[0] for s in log.lidar_snapshots])
    targets = duration_s * np.linspace(1.0 / N_INSTANTS, 1.0, N_INSTANTS)
    return sorted({int(np.argmin(np.abs(ts - x))) for x in targets})


def view_bounds(route_xy: np.ndarray, ego: np.ndarray, agents: np.ndarray) -> tuple[float, float, float, float]:
    """Axis limits ``(x0, x1, y0, y1)`` around the route (N, 2), the ego trace (T, >= 2) and the
    agents' traces (T, M, >= 2), ``MARGIN_M`` beyond them, widened to an aspect between 5:1 and
    1:2 so that a straight road still shows some roadside."""
    pts = [np.asarray(route_xy).reshape(-1, 2), ego[:, :2], agents[..., :2].reshape(-1, 2)]
    pts = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 2))
    pts = pts[np.isfinite(pts).all(1)]
    (x0, y0), (x1, y1) = pts.min(0) - MARGIN_M, pts.max(0) + MARGIN_M
    dx, dy = x1 - x0, y1 - y0
    if dy < dx / 5:  # a strip along a straight road: show some of the roadside
        cy, dy = 0.5 * (y0 + y1), dx / 5
        y0, y1 = cy - dy / 2, cy + dy / 2
    if dx < dy / 2:
        cx, dx = 0.5 * (x0 + x1), dy / 2
        x0, x1 = cx - dx / 2, cx + dx / 2
    return float(x0), float(x1), float(y0), float(y1)


def _critical(log: EpisodeLog, t: np.ndarray) -> tuple[int, str] | None:
    """Tick index and caption of the moment the close-up shows."""
    if not len(t):
        return None
    for kind in ("vehicle", "static"):
        cs = [c for c in log.contacts if c.kind == kind]
        if cs:
            k = int(np.clip(np.searchsorted(t, cs[0].t_s - 1e-9), 0, len(t) - 1))
            return k, f"first contact: {cs[0].name} at t = {cs[0].t_s:.1f} s"
    gaps = np.asarray(log.gap_m, float)
    if len(gaps) and np.isfinite(gaps).any():
        k = int(np.nanargmin(np.where(np.isfinite(gaps), gaps, np.nan)))
        return k, f"closest approach: gap {gaps[k]:.2f} m at t = {t[k]:.1f} s"
    return None


def _title(log: EpisodeLog) -> str:
    gap = "inf" if not np.isfinite(log.min_gap_m) else f"{log.min_gap_m:.2f}"
    first = f"{log.scenario}   seed {log.seed}   driver {log.driver}"
    second = (f"collisions {log.collisions} (static {log.static_collisions})   min gap {gap} m "
              f"(safe {log.safe_gap_m:g} m)   completion {100 * log.completion:.0f} %   "
              f"end: {log.end_reason} after {log.duration_s:.1f} s")
    return f"{first}\n{second}"


def plot_episode(log: EpisodeLog, layout: Layout, path: str | Path,
                 vehicle_params: VehicleParams | None = None) -> Path:
    """Write the top view of ``log`` (driven in ``layout``) to ``path`` (PNG); returns it."""
    params = vehicle_params or VehicleParams()
    path = Path(path)
    arr = log.arrays()
    t, ego, agents = arr["t_s"], arr["ego"], arr["agents"]
    route_xy = np.asarray(log.route_xy, float).reshape(-1, 2)
    x0, x1, y0, y1 = view_bounds(route_xy, ego, agents)
    width_in = 16.0
    over_h = float(np.clip(width_in * (y1 - y0) / (x1 - x0), 2.6, 9.0))
    crit = _critical(log, t)
    zoom_h = 4.6
    fig = Figure(figsize=(width_in, over_h + zoom_h + 1.0), layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 2, height_ratios=[over_h, zoom_h], width_ratios=[1.55, 1.0])
    ax = fig.add_subplot(gs[0, :])
    kinds = draw_scene(ax, layout, route_xy)
    _draw_traces(ax, ego, agents)

    snaps = _pick_snapshots(log, log.duration_s)
    legend_snaps = []
    for n, i in enumerate(snaps):
        ts, pts = log.lidar_snapshots[i]
        xy = _lidar_xy(pts)
        col = SNAPS[n % len(SNAPS)]
        ax.scatter(xy[:, 0], xy[:, 1], s=2.5, color=col, alpha=0.8, lw=0, zorder=5)
        legend_snaps.append((col, ts))
    instants = [int(np.clip(np.searchsorted(t, log.lidar_snapshots[i][0] - 1e-9), 0, len(t) - 1))
                for i in snaps] if len(t) else []
    if len(t) and (not instants or t[-1] - t[instants[-1]] > 0.5):
        instants.append(len(t) - 1)
    for n, k in enumerate(instants):
        _draw_footprints(ax, params, ego, agents, k)
        c = _centre(params, *ego[k, [0, 1, 3]])
        ax.annotate(f"t={t[k]:.1f} s", c, xytext=(0, 9 if n % 2 == 0 else -9), textcoords="offset points",
                    ha="center", va="bottom" if n % 2 == 0 else "top",
                    fontsize=8, color=EGO, zorder=10,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
    contacts = _contact_points(log, t)
    for xy, label, _ in contacts:
        ax.plot(*xy, marker="X", ms=11, color=CONTACT, mec="white", mew=1.0, zorder=9)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(log), fontsize=11, loc="left")
    if log.error:
        ax.text(0.005, 0.98, "error: " + log.error.strip().splitlines()[0][:140], transform=ax.transAxes,
                va="top", fontsize=9, color=CONTACT, zorder=11,
                bbox=dict(boxstyle="round", fc="white", ec=CONTACT, alpha=0.85))

    zx = fig.add_subplot(gs[1, 0])
    if crit is not None:
        k, caption = crit
        draw_scene(zx, layout, route_xy)
        _draw_traces(zx, ego, agents, lw=1.2)
        if log.lidar_snapshots:
            ts = np.array([s[0] for s in log.lidar_snapshots])
            i = int(np.argmin(np.abs(ts - t[k])))
            xy = _lidar_xy(log.lidar_snapshots[i][1])
            zx.scatter(xy[:, 0], xy[:, 1], s=3.0, color=LIDAR_ZOOM, alpha=0.8, lw=0, zorder=5)
            caption += f"   (lidar at t = {ts[i]:.1f} s)"
        for back in (20, 10):  # ghosts 2 s and 1 s earlier
            if k - back >= 0:
                _draw_footprints(zx, params, ego, agents, k - back, alpha=0.0, ls=":", lw=0.9)
        _draw_footprints(zx, params, ego, agents, k, alpha=0.45, lw=1.3)
        for xy, _, _ in contacts:
            zx.plot(*xy, marker="X", ms=13, color=CONTACT, mec="white", mew=1.2, zorder=9)
        centre = _centre(params, *ego[k, [0, 1, 3]])
        zx.set_xlim(centre[0] - ZOOM_W_M / 2, centre[0] + ZOOM_W_M / 2)
        zx.set_ylim(centre[1] - ZOOM_H_M / 2, centre[1] + ZOOM_H_M / 2)
        zx.set_aspect("equal", adjustable="box")
        zx.set_xlabel("x [m]")
        zx.set_ylabel("y [m]")
        zx.set_title(f"close-up, {caption}; dotted: 1 s and 2 s before", fontsize=10, loc="left")
        ax.add_patch(Polygon([[centre[0] - ZOOM_W_M / 2, centre[1] - ZOOM_H_M / 2],
                              [centre[0] + ZOOM_W_M / 2, centre[1] - ZOOM_H_M / 2],
                              [centre[0] + ZOOM_W_M / 2, centre[1] + ZOOM_H_M / 2],
                              [centre[0] - ZOOM_W_M / 2, centre[1] + ZOOM_H_M / 2]],
                             closed=True, fill=False, ec="#333333", lw=0.8, ls="--", zorder=8))
    else:
        zx.axis("off")
        zx.text(0.5, 0.5, "no other vehicle: no close-up", ha="center", va="center", transform=zx.transAxes)

    handles = [Patch(fc=ROAD, ec=ROAD_EDGE, label="road"),
               Line2D([], [], color=LANE, ls=(0, (4, 3)), lw=1.5, label="lane centre")]
    handles += [Patch(fc=BOX_STYLE.get(kd, OTHER_BOX)[0], ec=BOX_STYLE.get(kd, OTHER_BOX)[1],
                      label=BOX_STYLE.get(kd, OTHER_BOX)[2]) for kd in sorted(kinds)]
    handles += [Line2D([], [], color=ROUTE, lw=2.2, alpha=0.55, label="reference route"),
                Line2D([], [], color=EGO, lw=1.8, marker="o", ms=4, markevery=[0], label="ego (start o)")]
    handles += [Line2D([], [], color=AGENTS[j % len(AGENTS)], lw=1.6, label=name)
                for j, name in enumerate(log.agent_names)]
    handles += [Patch(fc="none", ec="#555555", label="footprints (ego label: time)")]
    handles += [Line2D([], [], ls="none", marker="o", ms=4, color=col, label=f"lidar hits t={ts:.1f} s")
                for col, ts in legend_snaps]
    if crit is not None and log.lidar_snapshots:
        handles.append(Line2D([], [], ls="none", marker="o", ms=4, color=LIDAR_ZOOM,
                              label="lidar hits (close-up)"))
    if contacts:
        handles.append(Line2D([], [], ls="none", marker="X", ms=10, color=CONTACT, mec="white",
                              label="contact: " + ", ".join(lb for _, lb, _ in contacts[:3])))
    lx = fig.add_subplot(gs[1, 1])
    lx.axis("off")
    leg = lx.legend(handles=handles, loc="center left", ncol=2, fontsize=9, frameon=True,
                    facecolor=GROUND, title="legend (axes in metres)", title_fontsize=9)
    leg.get_frame().set_edgecolor("#999999")
    for h in leg.legend_handles:  # white lane line readable on the legend's ground colour
        if isinstance(h, Line2D) and h.get_color() == LANE:
            h.set_color("#9a9a9a")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, facecolor="white")
    return path


__all__ = ["draw_scene", "plot_episode", "view_bounds"]
