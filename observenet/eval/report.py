"""Tables and plots of a closed-loop evaluation directory (the paper's Table I, Fig. 8, Fig. 10).

Everything here reads files on disk, the evaluation directory DIR written by the evaluation:
``DIR/episodes.csv`` (one row per scenario, seed and driver, columns scenario, seed, driver, the
metric keys of observenet.eval.metrics, end_reason, duration_s, wall_s, video, error) and ``DIR/series/<scenario>_<driver>_seed<NNN>.npz`` (per-tick series), so a report can
be rebuilt long after the episodes ran, and a sweep of runs summarised without re-running.

    write_results(DIR)        DIR/results.csv, DIR/results.md       (Table I)
    plot_fig8(DIR, name)      DIR/fig8_<name>.png                   (Fig. 8, one scenario)
    plot_trajectories(DIR, n) DIR/trajectories_<name>.png           (top view, all seeds)
    write_report(DIR)         all of the above for every scenario present
    summarise_sweep(SWEEP)    SWEEP/summary.csv, summary.md, fig10_*.png   (Fig. 10)

Statistics: "mean ± std" is over the episodes (seeds) of one scenario x driver, population
std (ddof=0); episodes whose ``error`` cell is non-empty are left out of every statistic and
counted in ``errors``. N_C (``collisions``) is summed over the seeds.

matplotlib is imported inside the plotting functions and drawn on bare ``Figure`` objects with
the Agg canvas (no pyplot, the process-wide backend is left alone), as sim_pybullet.plot does.
"""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .metrics import FALLBACK_KEYS, METRIC_KEYS

# --------------------------------------------------------------------------- columns

INT_COLUMNS = frozenset({"seed", "collisions", "static_collisions", "nmpc_fallbacks", "planner_fallbacks", "profile_fallbacks"})
BOOL_COLUMNS = frozenset({"route_completed"})
STR_COLUMNS = frozenset({"scenario", "driver", "end_reason", "video", "error", "job", "job_dir", "status",
                         "overrides", "ablation", "horizon", "seeds", "source"})
FLOAT_COLUMNS = frozenset({"e_ct_m", "e_phi_rad", "e_heading_rad", "e_a_mps2", "e_delta_rad", "completion_pct",
                           "min_gap_m", "min_ttc_s", "tick_ms_median", "tick_ms_p95", "duration_s", "wall_s"})
META_COLUMNS = ("scenario", "seed", "driver", "end_reason", "video", "error")
EXTRA_NUMERIC = ("duration_s", "wall_s")  # aggregated like metrics
TICK_KEYS = ("tick_ms_median", "tick_ms_p95")  # aggregated as a median over episodes
DRIVER_ORDER = ("dwa", "observenet", "no_kalman", "next_state_only", "const_vel", "oracle_cv", "oracle")
DRIVER_COLOURS = {"dwa": "#d62728", "observenet": "#1f5fbf", "no_kalman": "#ff7f0e",
                  "next_state_only": "#9467bd", "const_vel": "#8c564b", "oracle_cv": "#17becf", "oracle": "#2ca02c",
                  "reference": "#7f7f7f"}
_OTHER_COLOURS = ("#e377c2", "#bcbd22", "#393b79", "#637939")


def _parse_generic(text: str) -> Any:
    s = text.strip()
    if s == "":
        return None
    if s in ("True", "true", "False", "false"):
        return s in ("True", "true")
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    try:
        return float(s)  # also inf, -inf, nan
    except ValueError:
        return text


def _parse_bool(s: str) -> bool | None:
    s = s.strip().lower()
    if s == "":
        return None
    if s in ("true", "1", "yes", "1.0"):
        return True
    if s in ("false", "0", "no", "0.0"):
        return False
    raise ValueError(f"not a bool: {s!r}")


def _parse_cell(key: str, text: str) -> Any:
    """Typed value of one CSV cell; empty cells are None (ints, bools, strings) or nan (floats).
    Raises ValueError on a cell that does not parse as its column's type."""
    if key in STR_COLUMNS:
        return text
    if key in BOOL_COLUMNS:
        return _parse_bool(text)
    if key in INT_COLUMNS:
        s = text.strip()
        if s == "":
            return None
        try:
            return int(s)
        except ValueError:
            f = float(s)
            if not f.is_integer():
                raise
            return int(f)
    if key in FLOAT_COLUMNS:
        s = text.strip()
        return math.nan if s == "" else float(s)
    return _parse_generic(text)


def _typed_row(header: Sequence[str], record: Sequence[str]) -> dict[str, Any]:
    return {k: _parse_cell(k, v) for k, v in zip(header, record)}


def _read_csv(path: Path) -> list[dict[str, Any]]:
    """Typed rows of a CSV file; a torn last line (a writer killed mid-row: no final newline, or
    fewer cells than the header, or a cell that does not parse) is dropped."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        return []
    records: list[list[str]] = []
    torn_tail = False
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        for rec in reader:
            records.append(rec)
    except csv.Error:  # e.g. end of file inside a quoted cell
        torn_tail = True
    if not records:
        return []
    header = [h.strip() for h in records[0]]
    body = records[1:]
    ends_clean = text.endswith("\n") and not torn_tail
    rows = []
    for i, rec in enumerate(body):
        last = i == len(body) - 1
        if not any(c.strip() for c in rec):
            continue
        if len(rec) != len(header):
            if last:
                continue  # torn
            rec = (rec + [""] * len(header))[:len(header)]  # a malformed middle row: keep, padded
        try:
            row = _typed_row(header, rec)
        except ValueError:
            if last and not ends_clean:
                continue
            row = {k: _parse_generic(v) if k not in STR_COLUMNS else v for k, v in zip(header, rec)}
        rows.append(row)
    return rows


def read_episodes(dir: str | Path) -> list[dict[str, Any]]:
    """Typed rows of ``DIR/episodes.csv`` (or of the csv file given): ints, floats (inf and nan
    included; empty float cells are nan), bools, strings; a torn last line is dropped."""
    p = Path(dir)
    path = p if p.is_file() else p / "episodes.csv"
    return _read_csv(path)


# --------------------------------------------------------------------------- aggregation


def _is_error(row: dict) -> bool:
    e = row.get("error")
    return e is not None and str(e).strip() != ""


def _values(rows: Iterable[dict], key: str) -> list[float]:
    out = []
    for r in rows:
        v = r.get(key)
        if v is None or isinstance(v, str):
            continue
        v = float(v)
        if not math.isnan(v):
            out.append(v)
    return out


def _mean_std(vals: Sequence[float]) -> tuple[float, float]:
    if not vals:
        return math.nan, math.nan
    a = np.asarray(vals, float)
    if np.isinf(a).any():
        return float(np.mean(a)), math.nan
    return float(np.mean(a)), float(np.std(a))


def _driver_rank(driver: str, first_seen: dict[str, int]) -> tuple[int, int]:
    if driver in DRIVER_ORDER:
        return DRIVER_ORDER.index(driver), 0
    return len(DRIVER_ORDER), first_seen[driver]


def _seed_text(seeds: Iterable[int]) -> str:
    s = sorted(set(int(x) for x in seeds))
    if not s:
        return ""
    if s == list(range(s[0], s[-1] + 1)) and len(s) > 2:
        return f"{s[0]}-{s[-1]}"
    return ",".join(str(x) for x in s)


def _metric_columns(rows: Sequence[dict]) -> list[str]:
    """The metric columns to aggregate: the metric keys, duration/wall time, and any other numeric
    column the rows have."""
    keys = list(METRIC_KEYS)
    keys += [k for k in EXTRA_NUMERIC if k not in keys]
    seen = set(keys) | set(META_COLUMNS)
    for r in rows:
        for k, v in r.items():
            if k in seen:
                continue
            if isinstance(v, (int, float)):  # bools included
                keys.append(k)
                seen.add(k)
    present = set().union(*(r.keys() for r in rows)) if rows else set()
    return [k for k in keys if k in present]


def aggregate(rows: Sequence[dict]) -> list[dict[str, Any]]:
    """One row per (scenario, driver): scenarios in the order first seen, drivers in the order
    dwa, observenet, no_kalman, next_state_only, const_vel, oracle_cv, oracle, then others as first seen.

    Columns: scenario, driver, episodes (all rows), errors (rows with an error: excluded from
    every statistic), valid, seeds; collisions (N_C summed over the valid episodes),
    episodes_with_collision; for every other metric ``<key>_mean`` and ``<key>_std`` (ddof=0,
    nan cells ignored); the ``min_*`` metrics (inf when nothing came near) are averaged over
    their finite values and also get ``<key>_min`` and ``<key>_n_inf``; bools average to a
    fraction; tick_ms_median / tick_ms_p95 are the median over episodes; fallbacks_total sums
    the three fallback counters over the episodes.
    """
    groups: dict[tuple[str, str], list[dict]] = {}
    scen_seen: dict[str, int] = {}
    drv_seen: dict[str, int] = {}
    for r in rows:
        sc, dr = str(r.get("scenario") or ""), str(r.get("driver") or "")
        scen_seen.setdefault(sc, len(scen_seen))
        drv_seen.setdefault(dr, len(drv_seen))
        groups.setdefault((sc, dr), []).append(r)
    order = sorted(groups, key=lambda k: (scen_seen[k[0]], _driver_rank(k[1], drv_seen)))
    metrics = _metric_columns(rows)
    out = []
    for sc, dr in order:
        grp = groups[(sc, dr)]
        ok = [r for r in grp if not _is_error(r)]
        agg: dict[str, Any] = {"scenario": sc, "driver": dr, "episodes": len(grp),
                               "errors": len(grp) - len(ok), "valid": len(ok),
                               "seeds": _seed_text(r["seed"] for r in grp if isinstance(r.get("seed"), int))}
        coll = _values(ok, "collisions")
        agg["collisions"] = int(sum(coll))
        agg["episodes_with_collision"] = int(sum(1 for c in coll if c > 0))
        if "static_collisions" in metrics:  # absent from episodes.csv files of older versions
            agg["static_collisions"] = int(sum(_values(ok, "static_collisions")))
        for key in metrics:
            if key in ("collisions", "static_collisions"):
                continue
            vals = _values(ok, key)
            if key in TICK_KEYS:
                agg[key] = float(np.median(vals)) if vals else math.nan
                continue
            if key.startswith("min_"):
                fin = [v for v in vals if math.isfinite(v)]
                n_inf = len(vals) - len(fin)
                m, s = _mean_std(fin) if fin else ((math.inf, math.nan) if vals else (math.nan, math.nan))
                agg[f"{key}_mean"], agg[f"{key}_std"] = m, s
                agg[f"{key}_min"] = float(min(vals)) if vals else math.nan
                agg[f"{key}_n_inf"] = n_inf
                continue
            agg[f"{key}_mean"], agg[f"{key}_std"] = _mean_std(vals)
        fb = [k for k in FALLBACK_KEYS if k in metrics]
        if fb:
            agg["fallbacks_total"] = int(sum(sum(_values(ok, k)) for k in fb))
        out.append(agg)
    return out


# --------------------------------------------------------------------------- tables


def _cell_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # 'inf', 'nan', full precision
    return str(v)


def _write_csv(path: Path, rows: Sequence[dict]) -> Path:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell_text(r.get(c)) for c in cols])
    tmp.replace(path)
    return path


def fmt_num(x: Any, sig: int = 2) -> str:
    """``x`` with ``sig`` significant digits, fixed-point between 1e-4 and 1e4 (like the paper's
    0.0069 or 0.6), scientific outside; "inf", "–" for missing/nan."""
    if x is None:
        return "–"
    x = float(x)
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    if mag < -4 or mag >= 4:
        return f"{x:.{sig - 1}e}"
    dec = max(0, sig - 1 - mag)
    s = f"{x:.{dec}f}"
    # rounding up may add a digit (0.0999 -> 0.10): fine, still sig digits
    return s


def fmt_mean_std(mean: Any, std: Any, sig: int = 2) -> str:
    m = fmt_num(mean, sig)
    if m == "–":
        return m
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return m
    return f"{m} ± {fmt_num(std, sig)}"


# (column, aggregate key, lower is better) compared for the bold "best" per scenario
_BEST = (("N_C", "collisions", True), ("e_ct", "e_ct_m_mean", True), ("e_phi", "e_phi_rad_mean", True),
         ("e_a", "e_a_mps2_mean", True), ("e_delta", "e_delta_rad_mean", True),
         ("C", "completion_pct_mean", False))


def _best_sets(agg: Sequence[dict]) -> dict[tuple[str, str], set[str]]:
    """(scenario, driver) -> names of the columns where it is the best of its scenario (ties all
    bold; nothing bold where every driver ties or only one driver ran)."""
    out: dict[tuple[str, str], set[str]] = {(r["scenario"], r["driver"]): set() for r in agg}
    for sc in dict.fromkeys(r["scenario"] for r in agg):
        grp = [r for r in agg if r["scenario"] == sc and r.get("valid", 1) > 0]
        if len(grp) < 2:
            continue
        for col, key, lower in _BEST:
            vals = [(r, r.get(key)) for r in grp]
            vals = [(r, float(v)) for r, v in vals if v is not None and not math.isnan(float(v))]
            if len(vals) < 2:
                continue
            nums = [v for _, v in vals]
            best = min(nums) if lower else max(nums)
            hits = [r for r, v in vals if math.isclose(v, best, rel_tol=1e-9, abs_tol=1e-12)]
            if len(hits) == len(vals):
                continue  # all tie: nothing stands out
            for r in hits:
                out[(sc, r["driver"])].add(col)
    return out


def _bold(text: str, on: bool) -> str:
    return f"**{text}**" if on and text not in ("", "–") else text


def _seeds_header(agg: Sequence[dict]) -> str:
    counts = sorted({int(r.get("valid", 0)) for r in agg})
    eps = sum(int(r.get("episodes", 0)) for r in agg)
    errs = sum(int(r.get("errors", 0)) for r in agg)
    seeds = sorted({r.get("seeds", "") for r in agg} - {""})
    if len(counts) == 1:
        n = f"{counts[0]} seed{'s' if counts[0] != 1 else ''}"
    else:
        n = f"{counts[0]}-{counts[-1]} seeds"
    seed_txt = f" (seeds {seeds[0]})" if len(seeds) == 1 else ""
    err_txt = f"; {errs} episode{'s' if errs != 1 else ''} with an error left out" if errs else ""
    return (f"Closed-loop results over {n}{seed_txt} per scenario and driver, {eps} episodes in all"
            f"{err_txt}. N_C: collisions summed over the seeds; the other columns: mean ± std over "
            f"the seeds (population std); best per scenario in bold (as in the paper's Table I).")


def results_markdown(agg: Sequence[dict]) -> str:
    """The paper's Table I layout (plus min gap, collided episodes, fallbacks, tick time)."""
    best = _best_sets(agg)
    lines = ["# Closed-loop evaluation (Table I)", "", _seeds_header(agg), ""]
    head = ["Scenario", "Algorithm", "N_C", "e_ct [m]", "e_phi [rad]", "e_a [m/s²] / e_delta [rad]",
            "C_100% [%]", "min gap [m] mean (min)", "collided episodes", "static hits", "fallbacks", "tick ms",
            "episodes"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join([":---", ":---"] + ["---:"] * (len(head) - 2)) + "|")
    prev = None
    for r in agg:
        b = best[(r["scenario"], r["driver"])]
        none = r.get("valid", 0) == 0
        sc = r["scenario"] if r["scenario"] != prev else ""
        prev = r["scenario"]
        nc = "–" if none else str(r.get("collisions", "–"))
        ect = fmt_mean_std(r.get("e_ct_m_mean"), r.get("e_ct_m_std"))
        ephi = fmt_mean_std(r.get("e_phi_rad_mean"), r.get("e_phi_rad_std"))
        ea = fmt_mean_std(r.get("e_a_mps2_mean"), r.get("e_a_mps2_std"))
        ed = fmt_mean_std(r.get("e_delta_rad_mean"), r.get("e_delta_rad_std"))
        comp = fmt_mean_std(r.get("completion_pct_mean"), r.get("completion_pct_std"), sig=3)
        gap = fmt_num(r.get("min_gap_m_mean"))
        if gap != "–":
            gap = f"{gap} ({fmt_num(r.get('min_gap_m_min'))})"
        collided = "–" if none else f"{r.get('episodes_with_collision', 0)}/{r.get('valid', 0)}"
        st = r.get("static_collisions")
        st = "–" if st is None or none else str(st)
        fb = r.get("fallbacks_total")
        fb = "–" if fb is None or none else str(fb)
        tick = fmt_num(r.get("tick_ms_median"), sig=3)
        if tick != "–" and r.get("tick_ms_p95") is not None and not math.isnan(float(r["tick_ms_p95"])):
            tick = f"{tick} (p95 {fmt_num(r['tick_ms_p95'], sig=3)})"
        ep = str(r.get("episodes", 0))
        if r.get("errors"):
            ep += f" ({r['errors']} error{'s' if r['errors'] != 1 else ''})"
        cells = [sc, r["driver"], _bold(nc, "N_C" in b), _bold(ect, "e_ct" in b), _bold(ephi, "e_phi" in b),
                 f"{_bold(ea, 'e_a' in b)} / {_bold(ed, 'e_delta' in b)}", _bold(comp, "C" in b),
                 gap, collided, st, fb, tick, ep]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("e_ct: mean |cross-track error| (eq. 9); e_phi: mean |phi - phi_d + v/L delta| (eq. 10); "
                 "e_a / e_delta: mean |consecutive difference| of the commanded acceleration and steering "
                 "angle (eq. 11); C_100%: route completion. min gap: closest distance to another vehicle, "
                 "mean over seeds (worst seed); static hits: contacts with barriers, buildings and parked cars "
                 "(not in N_C, which counts other participants), summed over the seeds; fallbacks: NMPC + planner + profile fallbacks summed over "
                 "the seeds; tick ms: median (p95) of the driver's per-tick time, median over episodes.")
    return "\n".join(lines) + "\n"


def write_results(dir: str | Path) -> list[dict[str, Any]]:
    """Aggregate ``DIR/episodes.csv``; write ``DIR/results.csv`` (every aggregate column) and
    ``DIR/results.md`` (Table I layout). Returns the aggregate rows."""
    d = Path(dir)
    agg = aggregate(read_episodes(d))
    _write_csv(d / "results.csv", agg)
    (d / "results.md").write_text(results_markdown(agg), encoding="utf-8")
    return agg


# --------------------------------------------------------------------------- series on disk


def _order_drivers(drivers: Iterable[str]) -> list[str]:
    ds = list(dict.fromkeys(drivers))
    first = {d: i for i, d in enumerate(ds)}
    return sorted(ds, key=lambda d: _driver_rank(d, first))


def _colour(driver: str, drivers: Sequence[str]) -> str:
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


def _episode_rows(dir: Path, scenario: str) -> list[dict]:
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


def _load_series(dir: Path, scenario: str, *, include_errors: bool) -> list[tuple[dict, dict]]:
    out = []
    for r in _episode_rows(dir, scenario):
        if (_is_error(r) and not include_errors) or not isinstance(r.get("seed"), int):
            continue
        z = _load_npz(series_path(dir, scenario, r["driver"], r["seed"]))
        if z is not None:
            out.append((r, z))
    return out


def _stack(series: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tick mean, std and count over the series still running at each tick (nan-padded)."""
    n = max((len(s) for s in series), default=0)
    a = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        a[i, :len(s)] = np.asarray(s, float).ravel()
    cnt = np.isfinite(a).sum(0)
    with np.errstate(invalid="ignore"):
        mean = np.where(cnt > 0, np.nansum(a, 0) / np.maximum(cnt, 1), np.nan)
        var = np.where(cnt > 0, np.nansum((a - mean) ** 2, 0) / np.maximum(cnt, 1), np.nan)
    return mean, np.sqrt(var), cnt


FIG8_PANELS = (("e_ct", "e_ct [m] (signed)"), ("e_phi", "e_phi [rad] (eq. 10, signed)"),
               ("e_a", "e_a = |Δa| [m/s²]"), ("e_delta", "e_δ = |Δδ| [rad]"))


def plot_fig8(dir: str | Path, scenario: str) -> Path:
    """The paper's Fig. 8 for one scenario: e_ct, e_phi, e_a, e_delta per time step, the mean
    (line) and ± std (band) over the seeds, one colour per driver. Episodes have different lengths:
    they are aligned on the tick index and each tick averages the episodes still running then.
    Error episodes are left out. Writes ``DIR/fig8_<scenario>.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    d = Path(dir)
    eps = _load_series(d, scenario, include_errors=False)
    if not eps:
        raise FileNotFoundError(f"no series for scenario {scenario!r} under {d / 'series'}")
    drivers = _order_drivers(r["driver"] for r, _ in eps)
    dts = [float(np.median(np.diff(z["t_s"]))) for _, z in eps if "t_s" in z and len(z["t_s"]) > 1]
    dt = float(np.median(dts)) if dts else None
    fig = Figure(figsize=(9.0, 10.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(FIG8_PANELS), 1, sharex=True)
    for ax, (key, label) in zip(axes, FIG8_PANELS):
        for drv in drivers:
            ser = [z[key] for r, z in eps if r["driver"] == drv and key in z]
            if not ser:
                continue
            mean, std, _ = _stack(ser)
            k = np.arange(len(mean))
            col = _colour(drv, drivers)
            ax.plot(k, mean, color=col, lw=1.4, label=f"{drv} ({len(ser)} episodes)")
            ax.fill_between(k, mean - std, mean + std, color=col, alpha=0.2, lw=0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    tick = f" (Δt = {dt:g} s)" if dt else ""
    axes[-1].set_xlabel(f"time step{tick}: mean ± std over the episodes still running at each step")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{scenario}: per-step metrics, mean (line) and std (band) over seeds", fontsize=11)
    path = d / f"fig8_{scenario}.png"
    fig.savefig(path, dpi=100, facecolor="white")
    return path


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
    sim_pybullet.plot's scene helper), the reference route, and every driver's ego trace over every
    seed (one colour per driver; dashed: an episode that ended in an error), with an X at the last
    ego point of each episode with collisions > 0. Without a layout (the build failed), route and
    traces only. Writes ``DIR/trajectories_<scenario>.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415

    d = Path(dir)
    eps = _load_series(d, scenario, include_errors=True)
    rows = _episode_rows(d, scenario)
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
        from sim_pybullet.plot import ROUTE, _bounds, _draw_scene  # noqa: PLC0415
    except Exception as exc:  # noqa: BLE001
        ROUTE, _bounds, _draw_scene = "#2e9d3a", None, None
        layout = None
        layout_note = layout_note or f"layout not drawn ({type(exc).__name__})"

    egos = [np.asarray(z["ego"], float).reshape(-1, 5) for _, z in eps if "ego" in z]
    fig_w = 15.0
    bounds = None
    if _bounds is not None:
        allego = np.concatenate(egos) if egos else np.zeros((0, 5))
        bounds = _bounds(route_xy, allego, np.zeros((0, 0, 4)))
        fig_h = float(np.clip(fig_w * (bounds[3] - bounds[2]) / (bounds[1] - bounds[0]), 3.0, 12.0)) + 1.6
    else:
        fig_h = 7.0
    fig = Figure(figsize=(fig_w, fig_h), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    drawn_layout = False
    if layout is not None and _draw_scene is not None:
        try:
            _draw_scene(ax, layout, route_xy)
            drawn_layout = True
        except Exception as exc:  # noqa: BLE001
            layout_note = f"layout not drawn ({type(exc).__name__}: {str(exc)[:80]})"
    if not drawn_layout and len(route_xy):
        ax.plot(route_xy[:, 0], route_xy[:, 1], color=ROUTE, lw=2.2, alpha=0.55, zorder=4)
    drivers = _order_drivers(r["driver"] for r, _ in eps) if eps else []
    n_coll = 0
    for r, z in eps:
        if "ego" not in z:
            continue
        ego = np.asarray(z["ego"], float).reshape(-1, 5)
        if not len(ego):
            continue
        col = _colour(r["driver"], drivers)
        ax.plot(ego[:, 0], ego[:, 1], color=col, lw=0.8, alpha=0.75, ls="--" if _is_error(r) else "-", zorder=6)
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
    handles += [Line2D([], [], color=_colour(drv, drivers), lw=1.5, label=f"{drv} ({counts[drv]} episodes)")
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


def write_report(dir: str | Path) -> dict[str, Any]:
    """write_results and both plots for every scenario present. A failing plot is recorded in
    ``errors`` (key ``<plot>_<scenario>``) and never stops the tables or the other plots.
    Returns {"results": aggregate rows, "results_csv", "results_md", "figures": {scenario:
    {"fig8": path, "trajectories": path}}, "errors": {name: message}}."""
    d = Path(dir)
    agg = write_results(d)
    out: dict[str, Any] = {"results": agg, "results_csv": d / "results.csv", "results_md": d / "results.md",
                           "figures": {}, "errors": {}}
    for sc in dict.fromkeys(r["scenario"] for r in agg):
        figs = out["figures"].setdefault(sc, {})
        for name, fn in (("fig8", plot_fig8), ("trajectories", plot_trajectories)):
            try:
                figs[name] = fn(d, sc)
            except Exception as exc:  # noqa: BLE001
                out["errors"][f"{name}_{sc}"] = f"{type(exc).__name__}: {exc}"
    return out


# --------------------------------------------------------------------------- sweeps


def parse_horizon(value: Any) -> float:
    """'5s' / '5' / 5 / '500ms' -> seconds (5.0, 5.0, 5.0, 0.5); nan if it does not parse."""
    if value is None:
        return math.nan
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    m = re.fullmatch(r"\s*([+-]?\d+(?:\.\d*)?|[+-]?\.\d+)\s*(ms|s)?\s*", str(value))
    if not m:
        return math.nan
    x = float(m.group(1))
    return x / 1000.0 if m.group(2) == "ms" else x


def _read_overrides(job: Path) -> dict[str, Any]:
    """{key: value} of ``job/.hydra/overrides.yaml`` ('horizon=5s', '+x=1', '~y' ignored);
    horizon_s and ablation filled from ``.hydra/config.yaml`` where not overridden."""
    import yaml  # noqa: PLC0415

    out: dict[str, Any] = {}
    p = job / ".hydra" / "overrides.yaml"
    if p.exists():
        items = yaml.safe_load(p.read_text(encoding="utf-8")) or []
        for item in items:
            s = str(item).strip()
            if s.startswith("~") or "=" not in s:
                continue
            k, v = s.split("=", 1)
            out[k.lstrip("+").strip()] = v.strip()
    cfg_path = job / ".hydra" / "config.yaml"
    if cfg_path.exists() and ("horizon" not in out or "ablation" not in out):
        try:
            cfg = yaml.safe_load(cfg_path.read_text(encoding="utf-8")) or {}
        except Exception:  # noqa: BLE001
            cfg = {}
        if "horizon" not in out and isinstance(cfg.get("horizon_s"), (int, float)):
            out["horizon"] = f"{float(cfg['horizon_s']):g}s"
        abl = cfg.get("ablation")
        if "ablation" not in out and isinstance(abl, dict) and abl.get("name"):
            out["ablation"] = str(abl["name"])
    return out


# Where a training run (a sweep job) keeps its closed-loop evaluation: ClosedLoopEvaluation's
# out_dir is <run_dir>/closed_loop and its end-of-fit report goes to final/.
JOB_EVAL_DIR = Path("closed_loop") / "final"


def _job_dirs(sweep: Path) -> list[Path]:
    def key(p: Path):
        return (0, int(p.name), "") if p.name.isdigit() else (1, 0, p.name)
    dirs = [p for p in sweep.iterdir() if p.is_dir() and (p.name.isdigit() or (p / ".hydra").is_dir())]
    return sorted(dirs, key=key)


def _job_results(job: Path) -> tuple[list[dict] | None, str]:
    res = job / JOB_EVAL_DIR / "results.csv"
    if res.exists():
        rows = _read_csv(res)
        if rows:
            return rows, "results.csv"
    eps = job / JOB_EVAL_DIR / "episodes.csv"
    if eps.exists():
        rows = read_episodes(eps)
        if rows:
            return aggregate(rows), "episodes.csv"
    return None, ""


def _pool(rows: Sequence[dict], key: str) -> tuple[float, float]:
    """Mean and population std over all the episodes behind several aggregate rows, from their
    per-row mean, std and count (exact for ddof=0)."""
    n = m1 = m2 = 0.0
    for r in rows:
        c, m, s = r.get("valid"), r.get(f"{key}_mean"), r.get(f"{key}_std")
        if not c or m is None or math.isnan(float(m)):
            continue
        s = 0.0 if s is None or math.isnan(float(s)) else float(s)
        n += c
        m1 += c * float(m)
        m2 += c * (s * s + float(m) ** 2)
    if n == 0:
        return math.nan, math.nan
    mean = m1 / n
    return mean, math.sqrt(max(m2 / n - mean * mean, 0.0))


REPLICATE_KEYS = frozenset({"seed", "run_dir", "ckpt_path"})  # pooled in Fig. 10, not separate lines


def _is_replicate_key(key: str) -> bool:
    return key in REPLICATE_KEYS or key.startswith("hydra.")


def _series_label(row: dict, keys: Sequence[str]) -> str:
    parts = [str(row.get("driver", ""))]
    for k in keys:
        v = row.get(k)
        if v not in (None, "") and not (k == "ablation" and v == "none"):
            parts.append(f"{k}={v}")
    return " ".join(parts)


def _plot_fig10(sweep: Path, rows: Sequence[dict], override_keys: Sequence[str]) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    ok = [r for r in rows if r.get("status") == "ok" and not math.isnan(float(r.get("horizon_s", math.nan)))]
    label_keys = [k for k in override_keys if k != "horizon" and not _is_replicate_key(k)]
    scen = list(dict.fromkeys(r["scenario"] for r in ok))
    panels = ["all scenarios"] + (scen if len(scen) > 1 else [])
    labels = list(dict.fromkeys(_series_label(r, label_keys) for r in ok))

    def colour(i: int, label: str) -> str:
        drv = label.split(" ", 1)[0]
        if " " not in label and drv in DRIVER_COLOURS:
            return DRIVER_COLOURS[drv]
        pal = ("#1f5fbf", "#ff7f0e", "#9467bd", "#2ca02c", "#d62728", "#8c564b", "#e377c2", "#17becf")
        return pal[i % len(pal)]

    paths = []
    for what, fname, ylabel in (("ect", "fig10_ect_vs_horizon.png", "e_ct [m], mean ± std over episodes"),
                                ("nc", "fig10_collisions_vs_horizon.png", "N_C (collisions summed over seeds)")):
        fig = Figure(figsize=(6.0 * min(len(panels), 3), 4.2 * math.ceil(len(panels) / 3)), layout="constrained")
        FigureCanvasAgg(fig)
        ncol = min(len(panels), 3)
        nrow = math.ceil(len(panels) / ncol)
        for pi, panel in enumerate(panels):
            ax = fig.add_subplot(nrow, ncol, pi + 1)
            sel = ok if panel == "all scenarios" else [r for r in ok if r["scenario"] == panel]
            for li, lab in enumerate(labels):
                pts = [r for r in sel if _series_label(r, label_keys) == lab]
                hs = sorted({float(r["horizon_s"]) for r in pts})
                if not hs:
                    continue
                col = colour(li, lab)
                if what == "ect":
                    ms = [_pool([r for r in pts if float(r["horizon_s"]) == h], "e_ct_m") for h in hs]
                    mean = np.array([m for m, _ in ms])
                    std = np.array([s for _, s in ms])
                    ax.errorbar(hs, mean, yerr=std, color=col, marker="o", ms=4, capsize=3, lw=1.3, label=lab)
                    ax.fill_between(hs, mean - std, mean + std, color=col, alpha=0.12, lw=0)
                else:
                    nc = [sum(int(r.get("collisions") or 0) for r in pts if float(r["horizon_s"]) == h) for h in hs]
                    ax.plot(hs, nc, color=col, marker="o", ms=4, lw=1.3, label=lab)
            ax.set_xscale("log")
            ticks = sorted({float(r["horizon_s"]) for r in ok})
            ax.set_xticks(ticks)
            ax.set_xticklabels([f"{t:g}" for t in ticks])
            ax.minorticks_off()
            ax.set_xlabel("prediction horizon τ_o [s]")
            ax.set_ylabel(ylabel)
            ax.set_title(panel, fontsize=10)
            ax.grid(True, alpha=0.3)
            if pi == 0:
                ax.legend(fontsize=8)
        fig.suptitle("Ablation (Fig. 10): " + ("cross-track error" if what == "ect" else "collisions")
                     + " against the prediction horizon", fontsize=11)
        path = sweep / fname
        fig.savefig(path, dpi=100, facecolor="white")
        paths.append(path)
    return paths


def summarise_sweep(sweep_dir: str | Path, run_dirs: Sequence[str | Path] | None = None) -> list[dict[str, Any]]:
    """Summary of a Hydra sweep: for each job dir (``SWEEP/<n>/`` with ``.hydra/overrides.yaml``
    and ``closed_loop/final/results.csv``; ``closed_loop/final/episodes.csv`` is aggregated where results.csv is missing),
    its aggregate rows with the job's overrides as columns (``horizon``, ``horizon_s`` in seconds,
    ``ablation``, any other override key). A job without results gets one row with status
    ``missing``. Writes ``SWEEP/summary.csv``, ``SWEEP/summary.md`` and the Fig. 10 plots
    ``SWEEP/fig10_ect_vs_horizon.png`` and ``SWEEP/fig10_collisions_vs_horizon.png``: x the
    horizon in seconds, one line per driver and override combination (ablation and any other key
    but horizon; ``seed``, ``run_dir``, ``ckpt_path`` and ``hydra.*`` are pooled as replicates);
    e_ct pooled exactly over the episodes behind the rows, N_C summed; a panel for all scenarios
    pooled, then one per scenario. Returns the summary rows (missing jobs included)."""
    sweep = Path(sweep_dir)
    jobs = [Path(p) if Path(p).is_absolute() else sweep / p for p in run_dirs] if run_dirs is not None \
        else _job_dirs(sweep)
    per_job = []
    override_keys: list[str] = []
    for job in jobs:
        try:
            ov = _read_overrides(job)
        except Exception as exc:  # noqa: BLE001
            ov = {"overrides_error": f"{type(exc).__name__}: {exc}"}
        for k in ov:
            if k not in override_keys and k != "overrides_error":
                override_keys.append(k)
        try:
            res, source = _job_results(job)
        except Exception as exc:  # noqa: BLE001
            res, source = None, f"unreadable ({type(exc).__name__}: {exc})"
        per_job.append((job, ov, res, source))
    # horizon first, ablation second, the rest as first seen
    override_keys = ([k for k in ("horizon", "ablation") if k in override_keys]
                     + [k for k in override_keys if k not in ("horizon", "ablation")])
    rows: list[dict[str, Any]] = []
    for job, ov, res, source in per_job:
        base = {"job": job.name, "job_dir": str(job),
                "overrides": " ".join(f"{k}={v}" for k, v in ov.items() if k != "overrides_error")}
        for k in override_keys:
            base[k] = ov.get(k, "")
        base["horizon_s"] = parse_horizon(ov.get("horizon"))
        if res is None:
            rows.append({**base, "status": "missing", "source": source or "no closed_loop/final/results.csv",
                         "scenario": "", "driver": ""})
            continue
        for r in res:
            rows.append({**base, "status": "ok", "source": source, **r})
    _write_csv(sweep / "summary.csv", rows)
    (sweep / "summary.md").write_text(_summary_markdown(rows, override_keys), encoding="utf-8")
    try:
        _plot_fig10(sweep, rows, override_keys)
    except Exception as exc:  # noqa: BLE001
        with open(sweep / "summary.md", "a", encoding="utf-8") as f:
            f.write(f"\nFig. 10 plots failed: {type(exc).__name__}: {exc}\n")
    return rows


def _summary_markdown(rows: Sequence[dict], override_keys: Sequence[str]) -> str:
    ok = [r for r in rows if r.get("status") == "ok"]
    missing = [r for r in rows if r.get("status") != "ok"]
    jobs = list(dict.fromkeys(r["job"] for r in rows))
    lines = ["# Sweep summary", "",
             f"{len(jobs)} job dirs, {len(jobs) - len(missing)} with results, {len(missing)} missing. "
             "One row per job x scenario x driver; N_C summed over seeds, the rest mean ± std over seeds.", ""]
    head = ["job", *override_keys, "scenario", "driver", "N_C", "e_ct [m]", "e_phi [rad]",
            "e_a / e_delta", "C_100% [%]", "collided episodes", "episodes"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---"] * len(head)) + "|")
    for r in ok:
        cells = [str(r["job"]), *[str(r.get(k, "")) for k in override_keys], str(r.get("scenario", "")),
                 str(r.get("driver", "")), str(r.get("collisions", "–")),
                 fmt_mean_std(r.get("e_ct_m_mean"), r.get("e_ct_m_std")),
                 fmt_mean_std(r.get("e_phi_rad_mean"), r.get("e_phi_rad_std")),
                 f"{fmt_mean_std(r.get('e_a_mps2_mean'), r.get('e_a_mps2_std'))} / "
                 f"{fmt_mean_std(r.get('e_delta_rad_mean'), r.get('e_delta_rad_std'))}",
                 fmt_mean_std(r.get("completion_pct_mean"), r.get("completion_pct_std"), sig=3),
                 f"{r.get('episodes_with_collision', '–')}/{r.get('valid', '–')}",
                 str(r.get("episodes", "–"))]
        lines.append("| " + " | ".join(cells) + " |")
    if missing:
        lines += ["", "Missing (no results):"]
        lines += [f"- job {r['job']} ({r.get('overrides') or 'no overrides'}): {r.get('source')}" for r in missing]
    return "\n".join(lines) + "\n"


__all__ = ["aggregate", "fmt_mean_std", "fmt_num", "parse_horizon", "plot_fig8",
           "plot_trajectories", "read_episodes", "results_markdown", "series_path",
           "summarise_sweep", "write_report", "write_results"]
