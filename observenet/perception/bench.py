"""Timing of the perception stage on a real sweep; prints one JSON line.

    python -m observenet.perception.bench [--repeats 50] [--scenario multi_vehicle] [--seed 0]

voxel_ms / octomap_ms: the whole ``Perception.occupancy`` (filter + backend + projection) per
backend; filter_ms: ``filter_points`` alone; warp_ms: ``warp_grid`` of one 128 x 128 grid.
Medians over the repeats, in milliseconds. Imports the simulator: a tool, not part of the stage.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from . import GridSpec, Perception, PerceptionConfig, filter_points, sensor_to_ego, warp_grid


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def measure(scenario: str = "multi_vehicle", seed: int = 0, repeats: int = 50) -> dict:
    from sim_pybullet import scenarios  # noqa: PLC0415 - the simulator only for the benchmark
    from sim_pybullet.lidar import Lidar  # noqa: PLC0415

    with scenarios.build(scenario, seed) as sc:
        lidar = Lidar(sc.ego)
        scan = lidar.scan()
        points = sensor_to_ego(scan.points, lidar.mount_xyz)
    spec = GridSpec()
    out: dict = {"scenario": scenario, "seed": seed, "points": int(len(points)),
                 "grid_cells": spec.cells, "resolution_m": spec.resolution_m}
    cfg = PerceptionConfig()
    out["filtered_points"] = int(filter_points(points, cfg).sum())
    grids = {}
    for backend in ("voxel", "octomap"):
        try:
            per = Perception(spec, PerceptionConfig(backend=backend))
        except ImportError as exc:
            out[f"{backend}_ms"] = None
            out[f"{backend}_error"] = str(exc)
            continue
        out[f"{backend}_ms"] = _median_ms(lambda: per.occupancy(points), repeats)
        grids[backend] = per.occupancy(points)
    if len(grids) == 2:
        out["backends_differing_cells"] = int((grids["voxel"] != grids["octomap"]).sum())
    out["occupied_cells"] = int(grids["voxel"].sum())
    out["filter_ms"] = _median_ms(lambda: filter_points(points, cfg), repeats)
    g = grids["voxel"]
    out["warp_ms"] = _median_ms(lambda: warp_grid(g, (0.0, 0.0, 0.0), (3.0, 1.0, 0.2), spec), repeats)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="multi_vehicle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.scenario, args.seed, args.repeats)))


if __name__ == "__main__":
    main()
