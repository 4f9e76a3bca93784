"""What the figures of a report share: the per-tick series files of an evaluation directory
and one colour per driver.

An evaluation writes one ``DIR/series/<scenario>_<driver>_seed<NNN>.npz`` per episode (the
per-tick arrays of metrics.series, the ego trace, the route); the figures read them back
here, next to their episodes.csv rows.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from .report_csv import is_error, read_episodes

DRIVER_COLOURS = {"dwa": "#d62728", "observenet": "#1f5fbf", "no_kalman": "#ff7f0e",
                  "next_state_only": "#9467bd", "const_vel": "#8c564b", "oracle_cv": "#17becf", "oracle": "#2ca02c",
                  "reference": "#7f7f7f"}
_OTHER_COLOURS = ("#e377c2", "#bcbd22", "#393b79", "#637939")  # drivers not in DRIVER_COLOURS, in turn


def driver_colour(driver: str, drivers: Sequence[str]) -> str:
    """The colour of ``driver`` in a figure that draws ``drivers``: its DRIVER_COLOURS entry, else
    the next of the other colours by its place among the drivers without one."""
    if driver in DRIVER_COLOURS:
        return DRIVER_COLOURS[driver]
    others = [d for d in drivers if d not in DRIVER_COLOURS]
    return _OTHER_COLOURS[others.index(driver) % len(_OTHER_COLOURS)] if driver in others else "#000000"


def series_path(dir: str | Path, scenario: str, driver: str, seed: int) -> Path:
    return Path(dir) / "series" / f"{scenario}_{driver}_seed{int(seed):03d}.npz"


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except Exception:  # noqa: BLE001 (missing or torn file: that episode is skipped)
        return None


def episode_rows(dir: Path, scenario: str) -> list[dict]:
    """episodes.csv rows of ``scenario``; without episodes.csv, rows made up from the series file
    names (driver = the part between the scenario and ``_seed``)."""
    if (dir / "episodes.csv").exists():
        return [r for r in read_episodes(dir) if r.get("scenario") == scenario]
    rows = []
    for p in sorted((dir / "series").glob(f"{scenario}_*_seed*.npz")):
        m = re.fullmatch(re.escape(scenario) + r"_(.+)_seed(\d+)\.npz", p.name)
        if m:
            rows.append({"scenario": scenario, "driver": m.group(1), "seed": int(m.group(2)),
                         "collisions": None, "error": ""})
    return rows


def load_series(dir: Path, scenario: str, *, include_errors: bool) -> list[tuple[dict, dict]]:
    """(episodes.csv row, series arrays) of every episode of ``scenario`` whose series file
    loads; episodes with an error only with ``include_errors``."""
    out = []
    for r in episode_rows(dir, scenario):
        if (is_error(r) and not include_errors) or not isinstance(r.get("seed"), int):
            continue
        z = _load_npz(series_path(dir, scenario, r["driver"], r["seed"]))
        if z is not None:
            out.append((r, z))
    return out


__all__ = ["DRIVER_COLOURS", "driver_colour", "episode_rows", "load_series", "series_path"]
