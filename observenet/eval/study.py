"""The paper's ablation study (section IV.C, Fig. 10) from shipped models, without training.

``python -m observenet.evaluate study=ablation`` drives each study point's shipped model
(``observenet/weights/``): ``observenet`` and ``no_kalman`` for each horizon, ``next_state_only``
for the one-branch network, and ``dwa`` once as the reference that needs no model. Each point
keeps its own ``episodes.csv`` under ``out_dir/<model>/`` (resumable like every evaluation, so
the study may run in parts), and ``out_dir/summary.csv``, ``summary.md`` and the two Fig. 10
plots are rebuilt from all of them at the end. A point whose model is not shipped is listed as
missing, and the rest run.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

REFERENCE_DIR = "reference"  # out_dir/<this>: the drivers that need no model, run once
POINT_FILE = "study_point.json"  # what a point's dir is: horizon, ablation, model


@dataclass(frozen=True)
class StudyPoint:
    """One point of the study: the shipped model ``weights`` and the drivers it is driven by."""

    weights: str
    horizon_s: float  # the model's own horizon (next-state-only: its one frame)
    ablation: str  # none | next_state_only: the training ablation of the model
    drivers: tuple[str, ...]


# Fig. 10's points: horizons 1-20 s with the EKF on and off, and next-state-only
ABLATION_STUDY: tuple[StudyPoint, ...] = (
    *(StudyPoint(f"h{h}s", float(h), "none", ("observenet", "no_kalman")) for h in (1, 2, 5, 10, 20)),
    StudyPoint("next_state_only", 0.5, "next_state_only", ("next_state_only",)),
)
STUDIES = {"ablation": ABLATION_STUDY}
REFERENCE_DRIVERS = ("dwa",)


def point_overrides(point: StudyPoint) -> dict[str, str]:
    """The summary's columns of a point, as a training sweep's job has them from its overrides."""
    return {"horizon": f"{point.horizon_s:g}s", "ablation": point.ablation, "weights": point.weights}


def run_study(base, points: tuple[StudyPoint, ...] = ABLATION_STUDY, *,
              evaluate: Callable | None = None, log=lambda msg: print(msg, file=sys.stderr)) -> dict:
    """Drive every shipped point of ``points`` with the scenarios, seeds and settings of the
    ``EvalSpec`` ``base`` (its ``drivers`` and ``ckpt`` are the study's own), each into
    ``base.out_dir/<weights>/``, the reference drivers into ``base.out_dir/reference/``; then the
    summary and the Fig. 10 plots in ``base.out_dir``. Returns ``{"out_dir", "ran": [dirs],
    "missing": [model names not shipped], "summary": rows}``."""
    from .. import weights
    from .closed_loop import evaluate as closed_loop_evaluate
    from .report_sweep import summarise_sweep

    evaluate = evaluate or closed_loop_evaluate
    out = Path(base.out_dir)
    shipped = set(weights.shipped())
    missing = [p.weights for p in points if p.weights not in shipped]
    if missing:
        log(f"evaluate study: models not shipped yet, listed as missing: {', '.join(missing)}")
    dirs = [out / REFERENCE_DIR]
    evaluate(replace(base, drivers=REFERENCE_DRIVERS, ckpt=None, out_dir=str(dirs[0])))
    for p in points:
        d = out / p.weights
        d.mkdir(parents=True, exist_ok=True)
        (d / POINT_FILE).write_text(json.dumps(point_overrides(p), indent=1) + "\n", encoding="utf-8")
        dirs.append(d)
        if p.weights in shipped:
            log(f"evaluate study: {p.weights} ({', '.join(p.drivers)}) -> {d}")
            evaluate(replace(base, drivers=p.drivers, ckpt=p.weights, out_dir=str(d)))
    rows = summarise_sweep(out, run_dirs=dirs)
    log(f"evaluate study: summary in {out / 'summary.md'}, Fig. 10 in {out / 'fig10_ect_vs_horizon.png'} "
        f"and {out / 'fig10_collisions_vs_horizon.png'}")
    return {"out_dir": str(out), "ran": [str(d) for d in dirs], "missing": missing, "summary": rows}


__all__ = ["ABLATION_STUDY", "POINT_FILE", "REFERENCE_DIR", "REFERENCE_DRIVERS", "STUDIES", "StudyPoint",
           "point_overrides", "run_study"]
