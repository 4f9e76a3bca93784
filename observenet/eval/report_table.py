"""The paper's Table I of an evaluation directory: ``DIR/results.csv`` (every aggregate column
of report_aggregate.aggregate) and ``DIR/results.md`` (the table's layout, best per scenario in
bold), plus the number formatting the markdown tables share.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

from .report_aggregate import aggregate
from .report_csv import read_episodes, write_csv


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
    # rounding up may add a digit (0.0999 -> 0.10): still ``sig`` significant digits
    return s


def fmt_mean_std(mean: Any, std: Any, sig: int = 2) -> str:
    """"mean ± std", both by ``fmt_num``; the mean alone where the std is missing or nan."""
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
    """Aggregate ``DIR/episodes.csv``; write ``DIR/results.csv`` (every aggregate column, one row
    per scenario or town route and driver) and ``DIR/results.md`` (Table I layout of the six
    scenarios; the town suite's section of report_town when town routes ran). Returns the
    aggregate rows."""
    from sim_pybullet.scenarios.town import is_town

    from .report_town import town_aggregate, town_markdown  # report_town formats with this module's numbers

    d = Path(dir)
    rows = read_episodes(d)
    agg = aggregate(rows)
    write_csv(d / "results.csv", agg)
    town = town_aggregate(rows)
    six = [a for a in agg if not is_town(a["scenario"])]
    parts = ([results_markdown(six)] if six or not town else []) + ([town_markdown(town)] if town else [])
    (d / "results.md").write_text("\n".join(parts), encoding="utf-8")
    return agg


__all__ = ["fmt_mean_std", "fmt_num", "results_markdown", "write_results"]
