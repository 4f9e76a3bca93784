"""The town suite's report (issue 30, the paper's leaderboard experiment), from the town rows of
``DIR/episodes.csv`` alone:

    DIR/results_town.csv   one row per driver: every statistic below
    DIR/results.md         its "Town suite" section (``town_markdown``)
    DIR/fig9_town.png      Fig. 9: average infractions per route, by type and driver

Statistics: each route's value is first averaged over its repeats (the seeds that ran without
an error), then "mean ± std" is over the routes (population std, ddof=0). The driving score,
route completion and infraction penalty are the leaderboard's (``sim_pybullet.infractions``);
the average infractions per route of a type is the mean over routes of the route's mean count.
Rows with an ``error`` are left out and counted in ``errors``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sim_pybullet.infractions import KINDS
from sim_pybullet.scenarios.town import is_town

from .report_aggregate import finite_values, order_drivers
from .report_csv import is_error, read_episodes, write_csv
from .report_series import driver_colour
from .report_table import fmt_mean_std, fmt_num

SCORE_KEYS = ("driving_score", "route_completion", "infraction_penalty")  # fractions in [0, 1]
# Fig. 9's order and labels: the paper's types first, then route deviation.
INFRACTION_LABELS = {"collision_layout": "layout collision", "collision_pedestrian": "pedestrian collision",
                     "collision_vehicle": "vehicle collision", "red_light": "red light", "stop_sign": "stop sign",
                     "blocked": "blocked", "route_deviation": "route deviation"}


def town_rows(rows: Sequence[dict]) -> list[dict]:
    """The rows of town routes (``town_r00`` ...)."""
    return [r for r in rows if is_town(str(r.get("scenario") or ""))]


def route_means(rows: Sequence[dict], driver: str) -> dict[str, dict[str, float]]:
    """{route: {key: mean over its valid repeats}} of ``driver`` for SCORE_KEYS and KINDS;
    routes whose every repeat failed are absent."""
    out: dict[str, dict[str, float]] = {}
    by_route: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("driver") == driver and not is_error(r):
            by_route.setdefault(str(r["scenario"]), []).append(r)
    for route, grp in by_route.items():
        out[route] = {k: float(np.mean(v)) if (v := finite_values(grp, k)) else math.nan
                      for k in SCORE_KEYS + KINDS}
    return out


def town_aggregate(rows: Sequence[dict]) -> list[dict[str, Any]]:
    """One row per driver (the registry's order) of the town rows of ``rows``: driver, routes
    (with a valid episode), episodes, errors, repeats (valid episodes per route: "3" or "2-3"),
    ``<key>_mean`` / ``<key>_std`` over routes for SCORE_KEYS, and ``<kind>_per_route`` (with
    ``<kind>_per_route_std``) for every infraction kind."""
    town = town_rows(rows)
    out = []
    for driver in order_drivers(str(r["driver"]) for r in town):
        mine = [r for r in town if r["driver"] == driver]
        means = route_means(mine, driver)
        per_route = {}
        for r in mine:
            if not is_error(r):
                per_route[r["scenario"]] = per_route.get(r["scenario"], 0) + 1
        counts = sorted(set(per_route.values()))
        agg: dict[str, Any] = {"driver": driver, "routes": len(means), "episodes": len(mine),
                               "errors": sum(1 for r in mine if is_error(r)),
                               "repeats": "" if not counts else (str(counts[0]) if len(counts) == 1
                                                                 else f"{counts[0]}-{counts[-1]}")}
        for key in SCORE_KEYS:
            vals = finite_values(means.values(), key)
            agg[f"{key}_mean"] = float(np.mean(vals)) if vals else math.nan
            agg[f"{key}_std"] = float(np.std(vals)) if vals else math.nan
        for kind in KINDS:
            vals = finite_values(means.values(), kind)
            agg[f"{kind}_per_route"] = float(np.mean(vals)) if vals else math.nan
            agg[f"{kind}_per_route_std"] = float(np.std(vals)) if vals else math.nan
        out.append(agg)
    return out


def _pct(x: float) -> float:
    return 100.0 * x if x is not None and not math.isnan(x) else math.nan


def town_markdown(agg: Sequence[dict]) -> str:
    """The town section of results.md: the score table and the infractions per route."""
    routes = sorted({int(a["routes"]) for a in agg})
    n_routes = str(routes[0]) if len(routes) == 1 else f"{routes[0]}-{routes[-1]}"
    errs = sum(int(a["errors"]) for a in agg)
    lines = ["# Town suite (the leaderboard experiment, issue 30)", "",
             f"{n_routes} route{'s' if routes != [1] else ''} per driver. Each route's value is averaged over "
             f"its repeats first; mean ± std over the routes (population std). Driving score = route "
             f"completion x infraction penalty, per route, as the CARLA Leaderboard 1.0 scores "
             f"(sim_pybullet/infractions.py, docs/town.md)"
             + (f"; {errs} episode{'s' if errs != 1 else ''} with an error left out." if errs else "."), "",
             "| Algorithm | driving score [%] | route completion [%] | infraction penalty | routes | repeats "
             "| episodes |",
             "|:---|---:|---:|---:|---:|---:|---:|"]
    for a in agg:
        ds = fmt_mean_std(_pct(a["driving_score_mean"]), _pct(a["driving_score_std"]), sig=3)
        rc = fmt_mean_std(_pct(a["route_completion_mean"]), _pct(a["route_completion_std"]), sig=3)
        ip = fmt_mean_std(a["infraction_penalty_mean"], a["infraction_penalty_std"], sig=3)
        ep = str(a["episodes"]) + (f" ({a['errors']} error{'s' if a['errors'] != 1 else ''})" if a["errors"] else "")
        lines.append(f"| {a['driver']} | {ds} | {rc} | {ip} | {a['routes']} | {a['repeats'] or '–'} | {ep} |")
    lines += ["", "Average infractions per route (mean over the routes of each route's mean over its repeats):", "",
              "| Algorithm | " + " | ".join(INFRACTION_LABELS.values()) + " |",
              "|:---|" + "---:|" * len(INFRACTION_LABELS)]
    for a in agg:
        lines.append(f"| {a['driver']} | " + " | ".join(fmt_num(a[f"{k}_per_route"], sig=2)
                                                        for k in INFRACTION_LABELS) + " |")
    lines += ["", "Collisions count each new contact (one per body within 5 s); red light and stop sign: "
              "crossings of a stop line on red, or without a stop; blocked (no 1 m of progress in 60 s) and "
              "route deviation (more than 30 m off the route) end the route. Fig. 9: fig9_town.png."]
    return "\n".join(lines) + "\n"


def plot_fig9(dir: str | Path, agg: Sequence[dict] | None = None) -> Path:
    """Fig. 9: a grouped bar chart of the average infractions per route, one group per type and
    one bar per driver. Writes ``DIR/fig9_town.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    d = Path(dir)
    agg = town_aggregate(read_episodes(d)) if agg is None else agg
    if not agg:
        raise FileNotFoundError(f"no town episodes in {d / 'episodes.csv'}")
    kinds = list(INFRACTION_LABELS)
    drivers = [a["driver"] for a in agg]
    width = 0.8 / len(agg)
    fig = Figure(figsize=(6.0 + 0.6 * len(agg), 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    x = np.arange(len(kinds))
    top = 0.0
    for i, a in enumerate(agg):
        vals = [0.0 if math.isnan(a[f"{k}_per_route"]) else a[f"{k}_per_route"] for k in kinds]
        bars = ax.bar(x - 0.4 + width * (i + 0.5), vals, width, label=a["driver"],
                      color=driver_colour(a["driver"], drivers))
        ax.bar_label(bars, labels=[fmt_num(v) if v else "" for v in vals], fontsize=7)
        top = max(top, *vals)
    ax.set_ylim(0.0, max(1.2 * top, 0.1))  # the labels fit; an all-zero chart still has an axis
    ax.set_xticks(x, [INFRACTION_LABELS[k] for k in kinds], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("average infractions per route")
    ax.legend(fontsize=8)
    routes = sorted({int(a["routes"]) for a in agg})
    ax.set_title(f"Town suite: infractions per route ({routes[-1]} routes)", fontsize=10)
    path = d / "fig9_town.png"
    fig.savefig(path, dpi=100, facecolor="white")
    return path


def write_town_report(dir: str | Path) -> dict[str, Any]:
    """``DIR/results_town.csv`` and ``DIR/fig9_town.png`` from ``DIR/episodes.csv``; returns
    {"town": aggregate rows, "town_csv": path, "fig9": path, "markdown": the results.md section}.
    Nothing is written without town rows (``town`` is then [])."""
    d = Path(dir)
    agg = town_aggregate(read_episodes(d))
    if not agg:
        return {"town": [], "town_csv": None, "fig9": None, "markdown": ""}
    return {"town": agg, "town_csv": write_csv(d / "results_town.csv", agg), "fig9": plot_fig9(d, agg),
            "markdown": town_markdown(agg)}


__all__ = ["INFRACTION_LABELS", "SCORE_KEYS", "plot_fig9", "route_means", "town_aggregate", "town_markdown",
           "town_rows", "write_town_report"]
