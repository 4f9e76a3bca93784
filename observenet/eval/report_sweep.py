"""The summary of a Hydra sweep of training runs and the paper's Fig. 10 plots.

Each job dir of a sweep (``SWEEP/<n>/``) holds ``.hydra/overrides.yaml`` and the closed-loop
evaluation of its run under ``closed_loop/final/`` (results.csv, or episodes.csv to aggregate).
A point of the evaluation-only study (``observenet/eval/study.py``) holds ``study_point.json``
in place of the overrides and its evaluation in the dir itself.
``summarise_sweep`` gathers them into ``SWEEP/summary.csv`` and ``SWEEP/summary.md`` and plots
e_ct and N_C against the prediction horizon (``fig10_ect_vs_horizon.png``,
``fig10_collisions_vs_horizon.png``). The SweepSummary callback (observenet/eval/sweep.py) calls
it at the end of a multirun.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .report_aggregate import aggregate
from .report_csv import read_csv, read_episodes, write_csv
from .report_series import DRIVER_COLOURS
from .report_table import fmt_mean_std
from .study import POINT_FILE

# Where a training run (a sweep job) keeps its closed-loop evaluation: ClosedLoopEvaluation's
# out_dir is <run_dir>/closed_loop and its end-of-fit report goes to final/.
JOB_EVAL_DIR = Path("closed_loop") / "final"
REPLICATE_KEYS = frozenset({"seed", "run_dir", "ckpt_path"})  # pooled in Fig. 10, not separate lines
# keys that name a study point, as its horizon does: points along one line of Fig. 10, not lines
POINT_KEYS = frozenset({"study_point", "weights", "train"})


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
    point = job / POINT_FILE
    if point.exists():  # before .hydra/: a point resumed by a direct evaluate call has both
        return {str(k): str(v) for k, v in json.loads(point.read_text(encoding="utf-8")).items()}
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
        abl = cfg.get("ablation")
        # a next-state-only network predicts one frame: its horizon is frame_dt_s (training.train)
        key = "frame_dt_s" if isinstance(abl, dict) and abl.get("next_state_only") else "horizon_s"
        if "horizon" not in out and isinstance(cfg.get(key), (int, float)):
            out["horizon"] = f"{float(cfg[key]):g}s"
        if "ablation" not in out and isinstance(abl, dict) and abl.get("name"):
            out["ablation"] = str(abl["name"])
    return out


def _job_dirs(sweep: Path) -> list[Path]:
    def key(p: Path):
        return (0, int(p.name), "") if p.name.isdigit() else (1, 0, p.name)
    dirs = [p for p in sweep.iterdir() if p.is_dir() and (p.name.isdigit() or (p / ".hydra").is_dir())]
    return sorted(dirs, key=key)


def _job_results(job: Path) -> tuple[list[dict] | None, str]:
    for d in (job / JOB_EVAL_DIR, job):
        res = d / "results.csv"
        if res.exists():
            rows = read_csv(res)
            if rows:
                return rows, "results.csv"
        eps = d / "episodes.csv"
        if eps.exists():
            rows = read_episodes(eps)
            if rows:
                return aggregate(rows), "episodes.csv"
    return None, ""


def _is_reference(row: dict) -> bool:
    """A driver that uses no model (DWA): the same at every horizon, so one line across Fig. 10."""
    from observenet.registry import DRIVERS  # noqa: PLC0415

    e = DRIVERS.get(str(row.get("driver", "")))
    return e is not None and not e.needs_model and not e.takes_model_spec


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


def _is_replicate_key(key: str) -> bool:
    return key in REPLICATE_KEYS or key.startswith("hydra.")


def line_keys(override_keys: Sequence[str]) -> list[str]:
    """The override keys whose values make separate lines in Fig. 10: not the horizon (the
    x-axis), the replicates (pooled) or what names a study point (points along a line)."""
    return [k for k in override_keys if k != "horizon" and not _is_replicate_key(k) and k not in POINT_KEYS]


def _series_label(row: dict, keys: Sequence[str]) -> str:
    """The Fig. 10 line of a summary row: its driver and its values of ``keys`` (ablation=none
    left out)."""
    parts = [str(row.get("driver", ""))]
    for k in keys:
        v = row.get(k)
        if v not in (None, "") and not (k == "ablation" and v == "none"):
            parts.append(f"{k}={v}")
    return " ".join(parts)


def _plot_fig10(sweep: Path, rows: Sequence[dict], override_keys: Sequence[str]) -> list[Path]:
    """``SWEEP/fig10_ect_vs_horizon.png`` and ``SWEEP/fig10_collisions_vs_horizon.png`` of the
    summary rows (as ``summarise_sweep`` describes them); returns their paths."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    done = [r for r in rows if r.get("status") == "ok"]
    ref = [r for r in done if _is_reference(r)]
    ok = [r for r in done if not _is_reference(r) and not math.isnan(float(r.get("horizon_s", math.nan)))]
    label_keys = line_keys(override_keys)
    scen = list(dict.fromkeys(r["scenario"] for r in ok + ref))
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
            for drv in dict.fromkeys(r["driver"] for r in ref):
                pts = [r for r in ref if r["driver"] == drv and panel in ("all scenarios", r["scenario"])]
                if not pts:
                    continue
                if what == "ect":
                    y = _pool(pts, "e_ct_m")[0]
                else:  # collisions of one evaluation: a training sweep drives it in every job
                    jobs = {r["job"] for r in pts}
                    y = sum(int(r.get("collisions") or 0) for r in pts) / len(jobs)
                ax.axhline(y, color=DRIVER_COLOURS.get(drv, "#555555"), ls="--", lw=1.2,
                           label=f"{drv} (no model: the same at every horizon)")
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
            rows.append({**base, "status": "missing", "source": source or "no results.csv or episodes.csv",
                         "scenario": "", "driver": ""})
            continue
        for r in res:
            rows.append({**base, "status": "ok", "source": source, **r})
    write_csv(sweep / "summary.csv", rows)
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


__all__ = ["JOB_EVAL_DIR", "REPLICATE_KEYS", "parse_horizon", "summarise_sweep"]
