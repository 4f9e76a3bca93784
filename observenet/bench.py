"""``python -m observenet.bench control [--ckpt PATH] [--ticks N]``: one JSON line of the control
stack's timings on one CPU thread (median and p95 milliseconds).

A DWA driver and an ObserveNet driver (the given checkpoint, else a randomly initialised model:
the cost is the same) each drive ``--ticks`` ticks of the overtake scenario, seed 0; the keys:
  dwa_ms_*       DWA on the current grid (the DWA driver's planner stage)
  temporal_ms_*  the temporal planner with K = 10 (horizon 5 s at 0.5 s frames)
  profile_ms_median  TOPP-RA profile of the temporal plan
  nmpc_ms_*      NMPC solve, horizon 20 steps (the DWA driver's, warm-started tick to tick)
  tick_ms_*      a whole ObserveNet driver tick after the history is full: perception,
                 prediction, EKF, temporal planner, profile, NMPC
  python_control_ratio  python-control's ``optimal.solve_ocp`` time over ours on the same
                 NMPC problem (``observenet.control.bench_ocp``)
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def _stats(values, name: str, p95: bool = True) -> dict[str, float]:
    v = np.asarray(values, float)
    out = {f"{name}_ms_median": round(float(np.median(v)), 3)}
    if p95:
        out[f"{name}_ms_p95"] = round(float(np.percentile(v, 95)), 3)
    return out


def control(ckpt: str | None, ticks: int, scenario: str = "overtake", seed: int = 0) -> dict:
    import cv2
    import torch

    from sim_pybullet import scenarios
    from sim_pybullet.lidar import LidarConfig
    from sim_pybullet.runner import run_episode

    from .control.bench_ocp import python_control_ratio
    from .data.generate import perception_ray_region
    from .drivers import DWADriver, ObserveNetDriver
    from .model import ObserveNetModule
    from .perception import PerceptionConfig

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    lidar = LidarConfig(region=perception_ray_region(PerceptionConfig()))
    torch.manual_seed(0)
    module = ObserveNetModule.load(ckpt, horizon_s=5.0) if ckpt else ObserveNetModule(horizon_s=5.0)
    out = {"scenario": scenario, "seed": seed, "ticks": ticks, "checkpoint": ckpt, "threads": 1}
    dwa = DWADriver()
    with scenarios.build(scenario, seed) as sc:
        run_episode(sc, dwa, lidar_config=lidar, lidar_rng=np.random.default_rng(seed), max_ticks=ticks)
    out.update(_stats(dwa.stats.stage_ms["dwa"], "dwa"))
    out.update(_stats(dwa.stats.stage_ms["nmpc"], "nmpc"))
    net = ObserveNetDriver(module)
    with scenarios.build(scenario, seed) as sc:
        run_episode(sc, net, lidar_config=lidar, lidar_rng=np.random.default_rng(seed), max_ticks=ticks)
    s = net.stats
    warm = s.counters.get("warmup_ticks", 0)
    out.update(_stats(s.stage_ms["temporal"], "temporal"))
    out.update(_stats(s.stage_ms["profile"], "profile", p95=False))
    out.update(_stats(s.stage_ms["predict"], "predict"))
    out.update(_stats(s.stage_ms["tick"][warm:], "tick"))
    out["observenet_ticks_timed"] = len(s.stage_ms["tick"][warm:])
    ocp = python_control_ratio(n_solves=3)
    out["python_control_ratio"] = round(float(ocp["ratio"]), 1)
    out["python_control_ms"] = round(float(ocp["python_control_ms"]), 1)
    out["nmpc_cold_ms"] = round(float(ocp["ours_ms"]), 2)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m observenet.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("control", help="DWA, temporal planner, profile, NMPC and whole-tick timings")
    c.add_argument("--ckpt", default=None, help="an ObserveNetModule checkpoint (horizon 5 s); default: random init")
    c.add_argument("--ticks", type=int, default=150)
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    result = control(a.ckpt, a.ticks)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
