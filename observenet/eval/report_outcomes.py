"""The picture a reader looks at first: per scenario, how many episodes each driver collided in,
timed out in and completed (``DIR/outcomes.png``).

An episode with a collision counts as collided whatever its end; otherwise as completed when it
completed the route, else as timed out (the time limit, or a cut-short run). Error episodes are
left out, as in every statistic of the report.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from .report_aggregate import order_drivers
from .report_csv import read_episodes

OUTCOMES = ("collided", "timed_out", "completed")
OUTCOME_COLOURS = {"collided": "#d62728", "timed_out": "#ff7f0e", "completed": "#2ca02c"}


def outcome(row: dict) -> str:
    """``collided``, ``timed_out`` or ``completed`` (module docstring)."""
    if (row.get("collisions") or 0) > 0 or row.get("end_reason") == "collision":
        return "collided"
    return "completed" if row.get("end_reason") == "route_completed" else "timed_out"


def outcome_counts(rows: Sequence[dict]) -> dict[tuple[str, str], dict[str, int]]:
    """{(scenario, driver): {outcome: episodes}} over the rows without an error."""
    out: dict[tuple[str, str], dict[str, int]] = {}
    for r in rows:
        if r.get("error"):
            continue
        counts = out.setdefault((r["scenario"], r["driver"]), dict.fromkeys(OUTCOMES, 0))
        counts[outcome(r)] += 1
    return out


def plot_outcomes(dir: str | Path) -> Path:
    """One panel per scenario, a stacked bar per driver: collided, timed out, completed (the
    six scenarios; the town's routes have fig9_town.png). Writes ``DIR/outcomes.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    from sim_pybullet.scenarios.town import is_town

    d = Path(dir)
    counts = outcome_counts([r for r in read_episodes(d) if not is_town(str(r.get("scenario") or ""))])
    if not counts:
        raise FileNotFoundError(f"no episodes without an error in {d / 'episodes.csv'}")
    scenarios = list(dict.fromkeys(s for s, _ in counts))
    drivers = order_drivers(dr for _, dr in counts)
    cols = min(3, len(scenarios))
    rows = -(-len(scenarios) // cols)
    fig = Figure(figsize=(4.2 * cols, 0.45 * len(drivers) * rows + 1.6 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, sc in zip(axes, scenarios):
        names = [dr for dr in drivers if (sc, dr) in counts]
        left = [0] * len(names)
        for oc in OUTCOMES:
            n = [counts[(sc, dr)][oc] for dr in names]
            bars = ax.barh(names, n, left=left, color=OUTCOME_COLOURS[oc], label=oc.replace("_", " "))
            ax.bar_label(bars, labels=[str(v) if v else "" for v in n], label_type="center", fontsize=8, color="white")
            left = [a + b for a, b in zip(left, n)]
        ax.invert_yaxis()
        ax.set_title(sc, fontsize=10)
        ax.set_xlabel("episodes")
        ax.set_xlim(0, max(left))
    for ax in axes[len(scenarios):]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(OUTCOMES), fontsize=8)
    fig.suptitle("collided / timed out / completed episodes per driver", fontsize=11)
    path = d / "outcomes.png"
    fig.savefig(path, dpi=100, facecolor="white")
    return path


__all__ = ["OUTCOMES", "outcome", "outcome_counts", "plot_outcomes"]
