"""Dataset benchmark: one JSON line with generation and DataLoader throughput.

    python -m observenet.data.bench [--samples 2000] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from .dataset import open_splits
from .generate import GenerationSpec, generate, lidar_config

FULL_DATASET = 90_000


def measure(samples: int = 2000, workers: int = 2, tau_i: int = 5, horizon_s: float = 2.0,
            frame_dt_s: float = 0.5, loader_batches: int = 50, batch_size: int = 16) -> dict:
    from torch.utils.data import DataLoader

    from sim_pybullet.scenarios import SCENARIOS

    with tempfile.TemporaryDirectory() as tmp:
        # Shards of samples / (2 * workers): every worker gets work and the pool stays busy.
        spec = GenerationSpec(tuple(SCENARIOS), samples, max(1, samples // (2 * workers)), seed=12345)
        t0 = time.perf_counter()
        summary = generate(spec, tmp, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        tm = summary["timings"]
        busy = sum(t["episode_s"] for t in tm)
        share = {k: sum(t[f"{k}_s"] for t in tm) / busy for k in ("raycast", "physics", "perception", "expert")}
        splits = open_splits(tmp, grid=spec.grid, tau_i=tau_i, horizon_s=horizon_s, frame_dt_s=frame_dt_s)
        loader = DataLoader(splits["train"], batch_size=batch_size, shuffle=True, num_workers=2)
        it = iter(loader)
        next(it)  # worker start-up is not throughput
        t1 = time.perf_counter()
        n = 0
        for _ in range(loader_batches):
            try:
                n += len(next(it)["past_grids"])
            except StopIteration:
                break
        windows_per_s = n / (time.perf_counter() - t1)
        del it, loader
    sps = samples / wall
    return {"samples": samples, "workers": workers, "samples_per_s": round(sps, 1),
            "rays_cast": rays_cast(spec), "rays": lidar_config(spec).n_rays,
            "projected_90k_min": round(FULL_DATASET / sps / 60, 1),
            **{f"share_{k}": round(v, 3) for k, v in share.items()},
            "windows_per_s": round(windows_per_s, 1), "tau_i": tau_i, "horizon_s": horizon_s,
            "frame_dt_s": frame_dt_s, "batch_size": batch_size}


def rays_cast(spec: GenerationSpec) -> int:
    """Rays the generation's lidar casts per sweep (ray culling, ``perception_ray_region``)."""
    import numpy as np

    from sim_pybullet.lidar import ray_limits
    from sim_pybullet.vehicle import VehicleParams

    cfg = lidar_config(spec)
    if cfg.region is None:
        return cfg.n_rays
    pr = VehicleParams()
    mount = np.array([pr.centre_offset_m, 0.0, pr.height_m + cfg.mount_height_m])  # as Lidar's
    return int((ray_limits(cfg, mount, cfg.region) > 0).sum())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m observenet.data.bench")
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.samples, args.workers)))


if __name__ == "__main__":
    main()
