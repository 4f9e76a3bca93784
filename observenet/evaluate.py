"""``python -m observenet.evaluate``: the closed-loop evaluation from the command line.

Hydra stays here: ``main`` composes ``conf/evaluate.yaml`` and calls
``observenet.eval.closed_loop.evaluate`` with a typed ``EvalSpec``. ``out_dir/run_info.json`` keeps
the command, commit and CPU of each (re)start.
"""

from __future__ import annotations

import sys
from dataclasses import replace

import hydra
from omegaconf import DictConfig, OmegaConf

from sim_pybullet.config import default_out_dir, exit_on_config_error  # also registers the run dir's resolver

from . import config  # noqa: F401 - registers evaluate_schema
from .eval.closed_loop import (EvalConfigError, EvalSpec, evaluate, is_town, scenario_list, town_routes,
                               with_default_model)
from .eval.study import REFERENCE_DRIVERS, STUDIES, run_study
from .provenance import RunInfo


def spec_from_config(cfg) -> EvalSpec:
    c = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    sc = c["scenario"]
    scenarios, seeds = town_selection(scenario_list(sc["name"]), c["seeds"], c["repeats"], c["routes"])
    return EvalSpec(scenarios=scenarios, drivers=tuple(c["drivers"]), seeds=seeds,
                    first_seed=c["first_seed"], out_dir=str(c["out_dir"]), ckpt=c["ckpt"], workers=c["workers"],
                    video=c["video"], max_ticks=c["max_ticks"], lidar_noise_std_m=c["lidar_noise_std_m"],
                    oracle_horizon_s=c["oracle_horizon_s"], scenario_params=dict(sc.get("params") or {}),
                    real_time=c["real_time"], predict_precision=c["predict_precision"],
                    predict_prior_flow=c["predict_prior_flow"], predict_prior_gap_s=c["predict_prior_gap_s"],
                    predict_backend=c["predict_backend"],
                    temporal=dict(c.get("temporal") or {}), nmpc=dict(c.get("nmpc") or {}), ckpt_lbc=c["ckpt_lbc"],
                    ckpt_lbc_teacher=c["ckpt_lbc_teacher"], ckpt_wor=c["ckpt_wor"], wor_ego_params=c["wor_ego_params"])


def town_selection(scenarios: tuple[str, ...], seeds: int, repeats: int | None,
                   routes: list[str] | None) -> tuple[tuple[str, ...], int]:
    """(scenarios, seeds) with the town's keys applied: ``routes`` picks routes of scenario=town,
    ``repeats`` is the town's episodes per route (seeds). Either without the town fails."""
    town = bool(scenarios) and all(is_town(s) for s in scenarios)
    if routes is not None:
        if not town or len(scenarios) != len(town_routes(None)):
            raise EvalConfigError(f"routes={routes!r}: picks routes of the town; give scenario=town (or suite=town)")
        scenarios = town_routes(routes)
    if repeats is not None:
        if not town:
            raise EvalConfigError(f"repeats={repeats!r}: the town's episodes per route; the six scenarios take "
                                  f"seeds= (or give suite=town)")
        seeds = repeats
    return scenarios, seeds


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    default_out_dir(cfg)
    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    with exit_on_config_error("evaluation", EvalConfigError):
        spec = spec_from_config(cfg)
        if cfg.study is not None:
            points = study_points(cfg.study, cfg.ckpt)
            replace(spec, drivers=REFERENCE_DRIVERS).check()
        else:
            spec = with_default_model(spec, log=log)
            spec.check()
    RunInfo(spec.out_dir).start()  # the command and commit: `python -m observenet.weights screen` reads them
    if cfg.study is not None:
        run_study(spec, points, log=log)
    else:
        evaluate(spec)


def study_points(name: str, ckpt) -> tuple:
    """The points of the study ``name``; an unknown name, or a ``ckpt`` beside it, fails."""
    if name not in STUDIES:
        raise EvalConfigError(f"study={name!r}: choose from {', '.join(STUDIES)}")
    if ckpt is not None:
        raise EvalConfigError(f"ckpt={ckpt!r}: study={name} drives its own shipped models; drop ckpt")
    return STUDIES[name]


if __name__ == "__main__":
    main()
