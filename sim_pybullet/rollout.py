"""Roll a driver out over scenarios and seeds: one CSV row and one top-view PNG per episode.

    python -m sim_pybullet.rollout scenario=overtake driver=reference seeds=20 out_dir=DIR

Hydra stays at the edge: ``main`` composes ``conf/rollout.yaml`` and calls ``rollout(cfg)``,
which tests (and scripts) call directly with a config from ``config.make_config``.

Rows are appended to ``out_dir/episodes.csv`` as each episode finishes, so an interrupted
rollout keeps its finished rows, and a re-run with the same ``out_dir`` skips the
(scenario, seed, driver) rows already there. An exception while building or running one
episode is recorded in its row's ``error`` column (the traceback in ``<png stem>.error.txt``)
and the rollout goes on.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from . import scenarios
from .config import (ConfigError, RolloutConfig, default_out_dir, exit_on_config_error, scenario_names, to_config,
                     validate)
from .runner import Driver, EpisodeLog, ReferenceDriver, run_episode

# Driver name -> factory; one fresh driver per episode. Later drivers register here.
DRIVERS: dict[str, Callable[[], Driver]] = {
    "reference": ReferenceDriver,
}

CSV_NAME = "episodes.csv"
COLUMNS = ("scenario", "seed", "driver", "collisions", "static_collisions", "min_gap_m",
           "safe_gap_m", "unsafe", "completion", "duration_s", "end_reason", "ref_speed_mps",
           "contacts", "wall_s", "png", "error")
REQUIRED_COLUMNS = ("scenario", "seed", "driver")  # the resume key
SNAPSHOT_EVERY_S = 0.5  # lidar snapshots for the plot (it shows a few), ~30 ms of ray casts each


def episode_stem(scenario: str, driver: str, seed: int) -> str:
    return f"{scenario}_{driver}_seed{seed:03d}"


def _num(x: float, digits: int = 4) -> float | str:
    return "inf" if math.isinf(x) else round(float(x), digits)


def log_row(log: EpisodeLog, driver: str) -> dict[str, Any]:
    """The CSV row of a finished episode (``driver`` is the registry name)."""
    return {"scenario": log.scenario, "seed": log.seed, "driver": driver,
            "collisions": log.collisions, "static_collisions": log.static_collisions,
            "min_gap_m": _num(log.min_gap_m), "safe_gap_m": log.safe_gap_m,
            "unsafe": bool(log.min_gap_m < log.safe_gap_m), "completion": _num(log.completion),
            "duration_s": _num(log.duration_s, 2), "end_reason": log.end_reason,
            "ref_speed_mps": _num(log.ref_speed_mps, 3),
            "contacts": ";".join(f"{c.name}@{c.t_s:.1f}s" for c in log.contacts),
            "error": _one_line(log.error)}


def _one_line(error: str | None) -> str:
    return "" if not error else error.strip().splitlines()[0]


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a run killed mid-write), so that the next row
    starts on a line of its own instead of being glued to the torn one."""
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        with path.open("r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


class EpisodeCsv:
    """``episodes.csv``, appended one flushed row at a time; ``columns`` of a new file (an
    existing file keeps its own)."""

    def __init__(self, path: Path, columns: tuple[str, ...] = COLUMNS):
        self.path = path
        self.done: set[tuple[str, int, str]] = set()
        self.columns: tuple[str, ...] = tuple(columns)
        if path.exists() and path.stat().st_size > 0:
            _drop_torn_tail(path)
        if path.exists() and path.stat().st_size > 0:
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                header = tuple(reader.fieldnames or ())
                missing = [c for c in REQUIRED_COLUMNS if c not in header]
                if missing:
                    raise ConfigError(f"out_dir={str(path.parent)!r}: {path.name} has no column(s) "
                                      f"{missing}; use another out_dir")
                self.columns = header  # keep an older file's columns; extra keys are dropped
                for row in reader:
                    try:
                        self.done.add((row["scenario"], int(row["seed"]), row["driver"]))
                    except (TypeError, ValueError):  # a torn last line of an interrupted run
                        continue
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._write(dict(zip(self.columns, self.columns)))

    def _write(self, row: dict[str, Any]) -> None:
        buf = io.StringIO()
        csv.DictWriter(buf, self.columns, extrasaction="ignore", restval="").writerow(row)
        with self.path.open("a", newline="") as f:  # one write per row, flushed on close
            f.write(buf.getvalue())
            f.flush()

    def append(self, row: dict[str, Any]) -> None:
        self._write(row)
        self.done.add((row["scenario"], int(row["seed"]), row["driver"]))


def run_one(name: str, seed: int, driver_name: str, factory: Callable[[], Driver], *,
            params: Mapping[str, Any], out_dir: Path, plot: bool) -> dict[str, Any]:
    """Build, run and (optionally) plot one episode; never raises for the episode's own
    failures: they go to the row's ``error`` (first line) and ``<stem>.error.txt``."""
    stem = episode_stem(name, driver_name, seed)
    t0 = time.perf_counter()
    row: dict[str, Any] = {"scenario": name, "seed": seed, "driver": driver_name}
    errors: list[str] = []
    log = layout = None
    try:
        scenario = scenarios.build(name, seed, **params)
    except Exception as exc:  # noqa: BLE001 - recorded, the rollout goes on
        errors.append(f"build failed: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}")
        row["end_reason"] = "error"
    else:
        try:
            snapshots = tuple(np.arange(0.0, scenario.episode_s, SNAPSHOT_EVERY_S)) if plot else ()
            layout = scenario.world.layout
            log = run_episode(scenario, factory(), snapshot_times_s=snapshots)
        except Exception as exc:  # noqa: BLE001 - e.g. the driver factory itself
            errors.append(f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}")
            row["end_reason"] = "error"
        finally:
            scenario.close()
    if log is not None:
        row.update(log_row(log, driver_name))
        if log.error:
            errors.append(log.error)
    if plot and log is not None:
        png = out_dir / f"{stem}.png"
        try:
            from .plot import plot_episode  # matplotlib only when plotting

            plot_episode(log, layout, png)
            row["png"] = png.name
        except Exception as exc:  # noqa: BLE001 - a plot failure must not lose the row
            errors.append(f"plot failed: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}")
    if errors:
        row["error"] = " | ".join(_one_line(e) for e in errors)
        (out_dir / f"{stem}.error.txt").write_text("\n\n".join(errors))
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    return row


def rollout(cfg: DictConfig | RolloutConfig | Mapping, *,
            drivers: Mapping[str, Callable[[], Driver]] | None = None,
            progress: bool = True) -> list[dict[str, Any]]:
    """Run the episodes ``cfg`` asks for that ``out_dir/episodes.csv`` does not already hold;
    returns their rows. Every check (types, values, the driver name against ``drivers``,
    default ``DRIVERS``) happens before the first episode."""
    drivers = DRIVERS if drivers is None else drivers
    cfg = to_config(cfg)
    validate(cfg, drivers)
    params = OmegaConf.to_container(cfg.scenario.params, resolve=True)
    out_dir = Path(cfg.out_dir).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    table = EpisodeCsv(out_dir / CSV_NAME)
    wanted = [(name, seed) for name in scenario_names(cfg.scenario.name)
              for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds)]
    todo = [(n, s) for n, s in wanted if (n, s, cfg.driver) not in table.done]
    if len(todo) < len(wanted):
        print(f"rollout: skipping {len(wanted) - len(todo)} of {len(wanted)} episodes already in "
              f"{table.path}", file=sys.stderr)
    rows = []
    bar = tqdm(todo, desc=f"rollout {cfg.driver}", unit="ep", disable=not progress or not todo)
    for name, seed in bar:
        bar.set_postfix_str(f"{name} seed {seed}")
        row = run_one(name, seed, cfg.driver, drivers[cfg.driver], params=params,
                      out_dir=out_dir, plot=cfg.plot)
        table.append(row)
        rows.append(row)
    bar.close()
    _summary(rows, table.path)
    return rows


def _summary(rows: list[dict[str, Any]], path: Path) -> None:
    if not rows:
        print(f"rollout: nothing to run; results in {path}", file=sys.stderr)
        return
    n = len(rows)
    coll = sum(1 for r in rows if (r.get("collisions") or 0) > 0)
    unsafe = sum(1 for r in rows if r.get("unsafe") is True)
    errors = sum(1 for r in rows if r.get("error"))
    done = sum(1 for r in rows if r.get("end_reason") == "route_completed")
    print(f"rollout: {n} episodes: {done} completed, {coll} with collisions, {unsafe} unsafe, "
          f"{errors} errors; results in {path}", file=sys.stderr)


# conf/ sits at the repository root, beside this package (see config.CONF_DIR): "../conf"
# relative to this file, which holds for the editable install from a clone.
@hydra.main(version_base="1.3", config_path="../conf", config_name="rollout")
def main(cfg: DictConfig) -> None:
    default_out_dir(cfg)
    with exit_on_config_error("rollout", ConfigError):
        rollout(cfg)


if __name__ == "__main__":
    main()
