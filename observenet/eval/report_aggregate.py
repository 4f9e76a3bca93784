"""Per-scenario results: the episodes of episodes.csv aggregated per (scenario, driver).

Statistics: "mean ± std" is over the episodes (seeds) of one scenario x driver, population
std (ddof=0); episodes whose ``error`` cell is non-empty are left out of every statistic and
counted in ``errors``. N_C (``collisions``) is summed over the seeds.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import numpy as np

from ..registry import names
from .metrics import FALLBACK_KEYS, METRIC_KEYS, PASS_KEYS
from .report_csv import META_COLUMNS, is_error

EXTRA_NUMERIC = ("duration_s", "wall_s")  # aggregated like metrics
TICK_KEYS = ("tick_ms_median", "tick_ms_p95")  # aggregated as a median over episodes
# The order of drivers in every table and legend, the registry's; other drivers follow as first seen.
DRIVER_ORDER = names()


def finite_values(rows: Iterable[dict], key: str) -> list[float]:
    """The numbers under ``key`` in ``rows``, leaving out None, text and NaN."""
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


def order_drivers(drivers: Iterable[str]) -> list[str]:
    """The distinct ``drivers`` in DRIVER_ORDER, the others after them as first seen."""
    ds = list(dict.fromkeys(drivers))
    first = {d: i for i, d in enumerate(ds)}
    return sorted(ds, key=lambda d: _driver_rank(d, first))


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
    of the registry (``DRIVER_ORDER``), then others as first seen.

    Columns: scenario, driver, episodes (all rows), errors (rows with an error: excluded from
    every statistic), valid, seeds; collisions (N_C summed over the valid episodes),
    episodes_with_collision; for every other metric ``<key>_mean`` and ``<key>_std`` (ddof=0,
    nan cells ignored); the ``min_*`` metrics (inf when nothing came near) are averaged over
    their finite values and also get ``<key>_min`` and ``<key>_n_inf``; bools average to a
    fraction; tick_ms_median / tick_ms_p95 are the median over episodes; fallbacks_total sums
    the three fallback counters over the episodes; passes_completed_total and
    passes_aborted_total sum the pass counts.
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
        ok = [r for r in grp if not is_error(r)]
        agg: dict[str, Any] = {"scenario": sc, "driver": dr, "episodes": len(grp),
                               "errors": len(grp) - len(ok), "valid": len(ok),
                               "seeds": _seed_text(r["seed"] for r in grp if isinstance(r.get("seed"), int))}
        coll = finite_values(ok, "collisions")
        agg["collisions"] = int(sum(coll))
        agg["episodes_with_collision"] = int(sum(1 for c in coll if c > 0))
        if "static_collisions" in metrics:  # an episodes.csv of an older version has no such column
            agg["static_collisions"] = int(sum(finite_values(ok, "static_collisions")))
        for key in metrics:
            if key in ("collisions", "static_collisions"):
                continue
            vals = finite_values(ok, key)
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
            agg["fallbacks_total"] = int(sum(sum(finite_values(ok, k)) for k in fb))
        for k in PASS_KEYS:
            if k in metrics:
                agg[f"{k}_total"] = int(sum(finite_values(ok, k)))
        out.append(agg)
    return out


__all__ = ["DRIVER_ORDER", "EXTRA_NUMERIC", "TICK_KEYS", "aggregate", "order_drivers"]
