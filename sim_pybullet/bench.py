"""Throughput of the closed loop and of the lidar: ``python -m sim_pybullet.bench``.

Prints one JSON line:

- ``ticks_per_s``: control ticks per wall-clock second of a full closed loop in a real scenario
  (lidar scan, traffic updates, the reference driver's command, ``World.step``), every tick;
- ``rays_per_s``: rays per second through the full ``Lidar.scan`` (cast and conversion);
- ``lidar_overhead_ratio``: median ``Lidar.scan`` time over median ``Lidar.cast_raw`` time
  (the bare ``rayTestBatch`` calls of the same rays), measured interleaved in one process
  after a warm-up, so both see the same cache and clock state; the goal is <= 1.25;
- extras: ``n_rays``, ``scan_ms``, ``raw_ms``, ``tick_ms``, ``num_threads``, ``n_bodies``,
  ``scenario``, ``seed``, ``threads_scan_ms`` (median scan time per ``num_threads`` tried).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Sequence

import numpy as np

from .lidar import Lidar, LidarConfig
from .runner import Observation, ReferenceDriver
from .scenarios import build

DEFAULT_TICKS = 100
DEFAULT_REPEATS = 50
WARMUP = 5


def _lidar_times(lidar: Lidar, repeats: int) -> tuple[float, float]:
    """Median seconds of ``scan()`` and of ``cast_raw()``, alternated so that drifts in clock
    speed or cache state hit both alike."""
    for _ in range(WARMUP):
        lidar.scan()
        lidar.cast_raw()
    scan_s, raw_s = [], []
    for i in range(repeats):
        # Alternate which goes first, so neither always runs on the other's warm cache.
        pairs = [(lidar.scan, scan_s), (lidar.cast_raw, raw_s)]
        for fn, out in (pairs if i % 2 == 0 else pairs[::-1]):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return float(np.median(scan_s)), float(np.median(raw_s))


def _closed_loop_ticks_per_s(scenario, lidar: Lidar, ticks: int) -> float:
    """Ticks per second of: lidar scan, traffic updates, reference driver, world step."""
    world, ego = scenario.world, scenario.ego
    driver = ReferenceDriver()
    driver.reset(scenario)
    t0 = time.perf_counter()
    for _ in range(ticks):
        t = world.time_s
        state = ego.state()
        scan = lidar.scan()
        obs = Observation(t, state, ego.steering_rad(), scenario.route, scenario.ref_speed_mps, scan)
        ego.set_command(driver.act(obs))
        for agent in scenario.traffic:
            agent.update(t)
        world.step()
    return ticks / (time.perf_counter() - t0)


def measure(*, ticks: int = DEFAULT_TICKS, repeats: int = DEFAULT_REPEATS, scenario: str = "multi_vehicle",
            seed: int = 0, config: LidarConfig | None = None,
            thread_options: Sequence[int] = (0, 1, 2)) -> dict:
    """Run the benchmark and return the result dict (see the module docstring).

    The lidar ratio is measured on the freshly built scenario, before the closed loop moves
    anything; each ``num_threads`` in ``thread_options`` gets its own interleaved measurement,
    and the headline numbers are those of ``config.num_threads``.
    """
    if ticks < 1 or repeats < 1:
        raise ValueError(f"ticks and repeats must be >= 1, got {ticks}, {repeats}")
    config = config or LidarConfig()
    sc = build(scenario, seed)
    try:
        n_bodies = 1 + len(sc.world.static_ids) + len(sc.world.vehicles)  # ground included
        threads_scan_ms: dict[str, float] = {}
        threads_raw_ms: dict[str, float] = {}
        for nt in dict.fromkeys([config.num_threads, *thread_options]):  # headline first, no dups
            lid = Lidar(sc.ego, dataclasses.replace(config, num_threads=nt))
            scan_s, raw_s = _lidar_times(lid, repeats)
            threads_scan_ms[str(nt)] = scan_s * 1e3
            threads_raw_ms[str(nt)] = raw_s * 1e3
        scan_s = threads_scan_ms[str(config.num_threads)] / 1e3
        raw_s = threads_raw_ms[str(config.num_threads)] / 1e3
        lidar = Lidar(sc.ego, config)
        ticks_per_s = _closed_loop_ticks_per_s(sc, lidar, ticks)
    finally:
        sc.close()
    fastest = min(threads_scan_ms, key=threads_scan_ms.get)
    return {
        "ticks_per_s": round(ticks_per_s, 3),
        "rays_per_s": round(config.n_rays / scan_s, 1),
        "lidar_overhead_ratio": round(scan_s / raw_s, 4),
        "n_rays": config.n_rays,
        "scan_ms": round(scan_s * 1e3, 3),
        "raw_ms": round(raw_s * 1e3, 3),
        "tick_ms": round(1e3 / ticks_per_s, 3),
        "num_threads": config.num_threads,
        "threads_scan_ms": {k: round(v, 3) for k, v in threads_scan_ms.items()},
        "threads_raw_ms": {k: round(v, 3) for k, v in threads_raw_ms.items()},
        "fastest_num_threads": int(fastest),
        "n_bodies": n_bodies,
        "scenario": scenario,
        "seed": seed,
        "ticks": ticks,
        "repeats": repeats,
    }


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=DEFAULT_TICKS, help="closed-loop ticks timed")
    ap.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                    help="scan / cast_raw repetitions per num_threads setting")
    ap.add_argument("--scenario", default="multi_vehicle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-threads", type=int, default=0,
                    help="LidarConfig.num_threads of the headline numbers (0: Bullet decides)")
    ap.add_argument("--channels", type=int, default=LidarConfig.channels)
    ap.add_argument("--azimuth-steps", type=int, default=LidarConfig.azimuth_steps)
    args = ap.parse_args(argv)
    cfg = LidarConfig(channels=args.channels, azimuth_steps=args.azimuth_steps, num_threads=args.num_threads)
    result = measure(ticks=args.ticks, repeats=args.repeats, scenario=args.scenario, seed=args.seed,
                     config=cfg)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
