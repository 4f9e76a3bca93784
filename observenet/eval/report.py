"""Tables and plots of a closed-loop evaluation directory (the paper's Table I, Fig. 8, Fig. 10).

Everything here reads files on disk, the evaluation directory DIR written by the evaluation:
``DIR/episodes.csv`` (one row per scenario, seed and driver) and
``DIR/series/<scenario>_<driver>_seed<NNN>.npz`` (per-tick series), so a report can be rebuilt
long after the episodes ran, and a sweep of runs summarised without re-running.

    write_results(DIR)        DIR/results.csv, DIR/results.md       (Table I)
    plot_fig8(DIR, name)      DIR/fig8_<name>.png                   (Fig. 8, one scenario)
    plot_trajectories(DIR, n) DIR/trajectories_<name>.png           (top view, all seeds)
    plot_outcomes(DIR)        DIR/outcomes.png                      (collided / timed out / completed)
    write_town_report(DIR)    DIR/results_town.csv, DIR/fig9_town.png  (the town suite, Fig. 9)
    write_report(DIR)         all of the above for every scenario and town route present
                              (python -m observenet.eval.report DIR)
    summarise_sweep(SWEEP)    SWEEP/summary.csv, summary.md, fig10_*.png   (Fig. 10)

This module is the entry point and keeps every public name of the report in one place; each
concern lives in its own module:

    report_csv           typed reading and atomic writing of the CSV files
    report_aggregate     per-(scenario, driver) statistics of episodes.csv
    report_table         Table I: results.csv and results.md, number formatting
    report_series        the per-tick series files and the driver colours the figures share
    report_fig8          Fig. 8
    report_trajectories  the top view of a scenario's ego traces
    report_outcomes      the bar chart of episode outcomes per scenario and driver
    report_town          the town suite: driving score table and Fig. 9
    report_sweep         the sweep summary and Fig. 10

Statistics (report_aggregate): "mean ± std" is over the episodes (seeds) of one scenario x
driver, population std (ddof=0); episodes whose ``error`` cell is non-empty are left out of
every statistic and counted in ``errors``. N_C (``collisions``) is summed over the seeds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .report_aggregate import DRIVER_ORDER, EXTRA_NUMERIC, TICK_KEYS, aggregate
from .report_csv import (BOOL_COLUMNS, FLOAT_COLUMNS, INT_COLUMNS, META_COLUMNS, STR_COLUMNS,
                         read_episodes)
from .report_fig8 import FIG8_PANELS, plot_fig8
from .report_outcomes import plot_outcomes
from .report_series import DRIVER_COLOURS, series_path
from .report_sweep import JOB_EVAL_DIR, REPLICATE_KEYS, parse_horizon, summarise_sweep
from .report_table import fmt_mean_std, fmt_num, results_markdown, write_results
from .report_town import plot_fig9, town_aggregate, write_town_report
from .report_trajectories import plot_trajectories


def write_report(dir: str | Path) -> dict[str, Any]:
    """write_results, the outcomes chart, and both plots for every scenario present; for town
    routes write_town_report instead of the per-scenario plots. A failing plot is recorded in
    ``errors`` (key ``outcomes``, ``town`` or ``<plot>_<scenario>``) and never stops the tables
    or the other plots. Returns {"results": aggregate rows, "results_csv", "results_md",
    "outcomes": path, "figures": {scenario: {"fig8": path, "trajectories": path}}, "town":
    write_town_report's dict or None, "errors": {name: message}}."""
    from sim_pybullet.scenarios.town import is_town

    d = Path(dir)
    agg = write_results(d)
    out: dict[str, Any] = {"results": agg, "results_csv": d / "results.csv", "results_md": d / "results.md",
                           "outcomes": None, "figures": {}, "town": None, "errors": {}}
    six = list(dict.fromkeys(r["scenario"] for r in agg if not is_town(r["scenario"])))
    if len(six) < len(agg):
        try:
            out["town"] = write_town_report(d)
        except Exception as exc:  # noqa: BLE001
            out["errors"]["town"] = f"{type(exc).__name__}: {exc}"
    if six:
        try:
            out["outcomes"] = plot_outcomes(d)
        except Exception as exc:  # noqa: BLE001
            out["errors"]["outcomes"] = f"{type(exc).__name__}: {exc}"
    for sc in six:
        figs = out["figures"].setdefault(sc, {})
        for name, fn in (("fig8", plot_fig8), ("trajectories", plot_trajectories)):
            try:
                figs[name] = fn(d, sc)
            except Exception as exc:  # noqa: BLE001
                out["errors"][f"{name}_{sc}"] = f"{type(exc).__name__}: {exc}"
    return out


__all__ = ["aggregate", "fmt_mean_std", "fmt_num", "parse_horizon", "plot_fig8", "plot_fig9", "plot_outcomes",
           "plot_trajectories", "read_episodes", "results_markdown", "series_path",
           "summarise_sweep", "town_aggregate", "write_report", "write_results", "write_town_report",
           # constants, for code that reads the report's columns and layout
           "BOOL_COLUMNS", "DRIVER_COLOURS", "DRIVER_ORDER", "EXTRA_NUMERIC", "FIG8_PANELS", "FLOAT_COLUMNS",
           "INT_COLUMNS", "JOB_EVAL_DIR", "META_COLUMNS", "REPLICATE_KEYS", "STR_COLUMNS", "TICK_KEYS"]


if __name__ == "__main__":  # python -m observenet.eval.report DIR: rebuild DIR's report from DIR/episodes.csv
    import sys

    if len(sys.argv) != 2 or not (Path(sys.argv[1]) / "episodes.csv").is_file():
        sys.exit("usage: python -m observenet.eval.report DIR  (DIR holds the evaluation's episodes.csv)")
    written = write_report(sys.argv[1])
    print(f"report: {written['results_md']}" + "".join(f"\n  {k}: {v}" for k, v in written["errors"].items()))
