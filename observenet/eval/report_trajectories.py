"""The top view of one scenario of an evaluation directory: its road layout, the reference
route and every driver's ego trace over every seed (``DIR/trajectories_<scenario>.png``).

The layout is rebuilt from the scenario and drawn with ``sim_pybullet.plot.draw_scene``, the
same drawing as the per-episode top views of a rollout. matplotlib is imported inside the
plotting function and draws on a bare ``Figure`` with the Agg canvas (no pyplot).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .report_aggregate import order_drivers
from .report_csv import is_error
from .report_series import driver_colour, episode_rows, load_series


def _load_layout(scenario: str, seed: int):
    """(layout, route_xy) of ``scenario`` built for ``seed`` (the world is closed again)."""
    from sim_pybullet import scenarios  # noqa: PLC0415

    sc = scenarios.build(scenario, int(seed))
    try:
        return sc.world.layout, np.asarray(sc.route.points, float).reshape(-1, 2)
    finally:
        sc.close()


def plot_trajectories(dir: str | Path, scenario: str) -> Path:
    """Top view of ``scenario``: the road layout (rebuilt for the lowest seed present, drawn with
    sim_pybullet.plot.draw_scene), the reference route, and every driver's ego trace over every
    seed (one colour per driver; dashed: an episode that ended in an error), with an X at the last
    ego point of each episode with collisions > 0. Without a layout (the build failed), route and
    traces only. Writes ``DIR/trajectories_<scenario>.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415

    d = Path(dir)
    eps = load_series(d, scenario, include_errors=True)
    rows = episode_rows(d, scenario)
    seeds = [r["seed"] for r in rows if isinstance(r.get("seed"), int)]
    if not eps and not seeds:
        raise FileNotFoundError(f"no episodes of scenario {scenario!r} in {d}")
    seed0 = min(seeds) if seeds else None
    route_xy = np.zeros((0, 2))
    for r, z in sorted(eps, key=lambda e: e[0]["seed"]):
        if "route_xy" in z and len(z["route_xy"]):
            route_xy = np.asarray(z["route_xy"], float).reshape(-1, 2)
            break
    layout, layout_note = None, ""
    try:
        layout, built_route = _load_layout(scenario, seed0)
        if not len(route_xy):
            route_xy = np.asarray(built_route, float).reshape(-1, 2)
    except Exception as exc:  # noqa: BLE001
        layout_note = f"layout not drawn ({type(exc).__name__}: {str(exc)[:80]})"
    try:
        from sim_pybullet.plot import ROUTE, draw_scene, view_bounds  # noqa: PLC0415
    except Exception as exc:  # noqa: BLE001 (no simulator plot module: route and traces only)
        ROUTE, draw_scene, view_bounds = "#2e9d3a", None, None
        layout = None
        layout_note = layout_note or f"layout not drawn ({type(exc).__name__})"

    egos = [np.asarray(z["ego"], float).reshape(-1, 5) for _, z in eps if "ego" in z]
    fig_w = 15.0
    bounds = None
    if view_bounds is not None:
        allego = np.concatenate(egos) if egos else np.zeros((0, 5))
        bounds = view_bounds(route_xy, allego, np.zeros((0, 0, 4)))
        fig_h = float(np.clip(fig_w * (bounds[3] - bounds[2]) / (bounds[1] - bounds[0]), 3.0, 12.0)) + 1.6
    else:
        fig_h = 7.0
    fig = Figure(figsize=(fig_w, fig_h), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    drawn_layout = False
    if layout is not None and draw_scene is not None:
        try:
            draw_scene(ax, layout, route_xy)
            drawn_layout = True
        except Exception as exc:  # noqa: BLE001
            layout_note = f"layout not drawn ({type(exc).__name__}: {str(exc)[:80]})"
    if not drawn_layout and len(route_xy):
        ax.plot(route_xy[:, 0], route_xy[:, 1], color=ROUTE, lw=2.2, alpha=0.55, zorder=4)
    drivers = order_drivers(r["driver"] for r, _ in eps) if eps else []
    n_coll = 0
    for r, z in eps:
        if "ego" not in z:
            continue
        ego = np.asarray(z["ego"], float).reshape(-1, 5)
        if not len(ego):
            continue
        col = driver_colour(r["driver"], drivers)
        ax.plot(ego[:, 0], ego[:, 1], color=col, lw=0.8, alpha=0.75, ls="--" if is_error(r) else "-", zorder=6)
        if (r.get("collisions") or 0) > 0:
            n_coll += 1
            ax.plot(ego[-1, 0], ego[-1, 1], marker="X", ms=9, color=col, mec="black", mew=0.8, zorder=9)
    if not eps:
        ax.text(0.5, 0.5, f"no ego series under {d / 'series'}", transform=ax.transAxes, ha="center",
                va="center", fontsize=11, color="#d62728")
    if bounds is not None:
        ax.set_xlim(bounds[0], bounds[1])
        ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal", adjustable="box" if bounds is not None else "datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    counts = {drv: sum(1 for r, _ in eps if r["driver"] == drv) for drv in drivers}
    handles = [Line2D([], [], color=ROUTE, lw=2.2, alpha=0.55, label="reference route")]
    handles += [Line2D([], [], color=driver_colour(drv, drivers), lw=1.5, label=f"{drv} ({counts[drv]} episodes)")
                for drv in drivers]
    if n_coll:
        handles.append(Line2D([], [], ls="none", marker="X", ms=9, color="#777777", mec="black",
                              label=f"collision (last ego point), {n_coll} episode{'s' if n_coll != 1 else ''}"))
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.85)
    title = f"{scenario}: ego traces over {len(eps)} episodes"
    if seed0 is not None and drawn_layout:
        title += f"; layout of seed {seed0}"
    if layout_note:
        title += f"; {layout_note}"
    ax.set_title(title, fontsize=10, loc="left")
    path = d / f"trajectories_{scenario}.png"
    fig.savefig(path, dpi=100, facecolor="white")
    return path



__all__ = ["plot_trajectories"]
