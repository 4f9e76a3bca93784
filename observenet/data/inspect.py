"""Look at a dataset: counts per scenario and a montage of grids along one episode.

    python -m observenet.data.inspect DIR [--episode N] [--frames 8] [--every-s 1.0] [--out PNG]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

from ..perception import GridSpec, rasterise_route, world_to_ego
from .format import DatasetError, read_shard, unpack_grids
from .dataset import TICK_DT_S, list_episodes


def counts(root: Path) -> dict[str, dict[str, int]]:
    """Episodes, samples and collision episodes per scenario."""
    paths, refs = list_episodes(root)
    out: dict[str, dict[str, int]] = collections.defaultdict(lambda: {"episodes": 0, "samples": 0, "collision_episodes": 0})
    for path in paths:
        for e in read_shard(path).episodes:
            c = out[e.scenario]
            c["episodes"] += 1
            c["samples"] += e.length
            c["collision_episodes"] += int(e.collisions > 0)
    return dict(out)


def montage(root: Path, out_png: Path, *, episode: int = 0, frames: int = 8, every_s: float = 1.0) -> Path:
    """Grids of one episode at ``every_s`` spacing, each in its own ego frame, with the
    reference route (green) and the ego's trace so far (blue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths, refs = list_episodes(root)
    if not 0 <= episode < len(refs):
        raise ValueError(f"--episode {episode} out of range: the dataset has {len(refs)} episodes")
    ref = refs[episode]
    shard = read_shard(paths[ref.shard])
    meta = shard.meta
    h, w = meta["grid_shape"]
    spec_meta = json.loads((root / "meta.json").read_text())["spec"]["grid"]
    grid = GridSpec(**spec_meta)
    e = meta["episodes"][ref.episode]
    step = max(1, int(round(every_s / TICK_DT_S)))
    rows = np.arange(ref.start, ref.start + ref.length, step)[:frames]
    grids = unpack_grids(np.asarray(shard.arrays["grids"][rows]), w)
    states = np.asarray(shard.arrays["states"][ref.start:ref.start + ref.length], np.float64)
    route = np.asarray(shard.arrays["routes"][e["route_start"]:e["route_start"] + e["route_length"]], np.float64)
    cols = min(4, len(rows))
    nrows = int(np.ceil(len(rows) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(3.2 * cols, 3.4 * nrows), squeeze=False)
    half = grid.size_m / 2
    extent = (half, -half, -half + grid.forward_offset_m, half + grid.forward_offset_m)  # y left..right, x back..front
    for ax, row, g in zip(axes.flat, rows, grids):
        pose = states[row - ref.start][[0, 1, 3]]
        img = np.full((h, w, 3), 255, np.uint8)
        img[g > 0] = (40, 40, 40)
        img[rasterise_route(route, pose, grid) > 0] = (60, 170, 90)
        ax.imshow(img, extent=extent, interpolation="nearest")
        trace = world_to_ego(states[: row - ref.start + 1, :2], pose)
        ax.plot(trace[:, 1], trace[:, 0], color="#1c7ed6", lw=1.5)
        ax.plot([0], [0], marker="^", color="#1c7ed6", ms=6)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_title(f"t = {(row - ref.start) * TICK_DT_S:.1f} s", fontsize=9)
        ax.set_xlabel("y (left) [m]", fontsize=8)
        ax.set_ylabel("x (forward) [m]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(rows):]:
        ax.axis("off")
    fig.suptitle(f"{ref.scenario} seed {ref.seed}: {ref.length} samples, end: {e['end_reason']}", fontsize=10)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m observenet.data.inspect", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--every-s", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=None, help="PNG path (default: DIR/montage_epNNN.png)")
    args = ap.parse_args(argv)
    try:
        table = counts(args.dir)
        print(f"{'scenario':<20} {'episodes':>8} {'samples':>8} {'collided':>8}")
        for name, c in sorted(table.items()):
            print(f"{name:<20} {c['episodes']:>8} {c['samples']:>8} {c['collision_episodes']:>8}")
        print(f"{'total':<20} {sum(c['episodes'] for c in table.values()):>8} "
              f"{sum(c['samples'] for c in table.values()):>8}")
        out = args.out or args.dir / f"montage_ep{args.episode:03d}.png"
        print(f"montage: {montage(args.dir, out, episode=args.episode, frames=args.frames, every_s=args.every_s)}")
    except (DatasetError, ValueError) as exc:
        print(f"inspect: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
