"""Cars that have just entered the grid: how well the network and the optical flow carry them.

``python -m observenet.model.entering [--model h5s] [--data-dir D] [--per-bin 150] [--out DIR]``
reads the test split of a format-2 dataset (its privileged layer holds every vehicle's true state
at every tick) and writes ``entering.json`` and ``entering.png`` to ``DIR``.

Frames are ``frame_dt_s`` (0.5 s) apart: a car closing at 20 m/s moves 12.5 cells between two of
them, so the flow between the two newest frames may lose it. For every test window and every
other vehicle inside the grid's square at the window's anchor:

- its *age on the grid*: the time since it last came inside the square (in the ego frame of each
  tick). A vehicle already inside at its episode's first tick has no age and is left out.
- *seen*: at least ``SEEN_CELLS`` occupied cells of the newest observed frame inside its footprint.
- the *flow's speed*: the mean optical-flow displacement (``backward_flow`` of the two newest
  frames, the motion prior's) over those cells, per ``frame_dt_s``, along the vehicle's heading,
  against its true speed (world motion, in the anchor's axes); and the same from the newest frame
  and the lidar frame ``FLOW_GAPS_TICKS`` ticks before it (a denser recent history).
- a predictor's *implied speed* at each future step ``t``: the shift of the vehicle's present
  footprint along its heading that maximises the mean predicted probability over the shifted
  footprint (the target frame's static cells masked out, shifts up to +-``MAX_SPEED_MPS * t``),
  divided by ``t``, against its true displacement along the heading divided by ``t``. For the network and for the constant-velocity
  prediction (which moves the newest frame by the flow). Where no shift reaches a mean of
  ``CARRIED_P`` the predictor has lost the car: no speed is implied, and the share of lost
  cars is reported beside the error of the others.
- the mean predicted probability inside its true future footprint, and the share of those cells
  above the temporal planner's threshold: how much of the car the planner gets to avoid.

Results are grouped by age on the grid (``AGE_BINS_S``): cars in their first second against cars
the memory has seen for longer.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

AGE_BINS_S = (0.0, 0.5, 1.0, 2.0, np.inf)  # [0, 0.5), [0.5, 1), [1, 2), >= 2 s on the grid
SEEN_CELLS = 3  # occupied cells of the newest frame inside the footprint: the lidar sees the car
CARRIED_P = 0.1  # a predictor carries the car at a step if some shift of its footprint averages this much
FLOW_GAPS_TICKS = (1, 2)  # also the flow from frames 0.1 and 0.2 s apart: the denser history's lever
MAX_SPEED_MPS = 25.0  # the displacement search radius per second ahead (scenario cars: <= 12 m/s, the ego <= 12)


def ages_on_grid(ego: np.ndarray, agents: np.ndarray, spec, tick_dt_s: float) -> np.ndarray:
    """(T, M) seconds each vehicle has been inside the grid's square, NaN outside or when it was
    inside at the first tick. ``ego`` (T, 4) and ``agents`` (T, M, 4) world ``[x, y, v, phi]`` of
    one episode, NaN rows for absent vehicles."""
    c, s = np.cos(ego[:, 3:4]), np.sin(ego[:, 3:4])
    dx, dy = agents[..., 0] - ego[:, 0:1], agents[..., 1] - ego[:, 1:2]
    x, y = c * dx + s * dy, -s * dx + c * dy  # (T, M) ego frame
    with np.errstate(invalid="ignore"):
        inside = ((x < spec.x_max_m) & (x >= spec.x_max_m - spec.size_m)
                  & (y < spec.y_max_m) & (y >= spec.y_max_m - spec.size_m))
    t = np.arange(len(ego))[:, None]
    came_in = inside & ~np.vstack([np.zeros((1, inside.shape[1]), bool), inside[:-1]])
    last_entry = np.maximum.accumulate(np.where(came_in, t, -1), axis=0)
    # a stay that began at tick 0 (last_entry 0) has no known entry
    return np.where(inside & (last_entry > 0), (t - last_entry) * tick_dt_s, np.nan)


def implied_speed(prob: torch.Tensor, footprint: np.ndarray, heading: float, steps_s: np.ndarray,
                  resolution_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(K,) m/s along ``heading`` (rad, the grid's frame) and (K,) scores: at each step ``t`` the
    shift ``s`` of ``footprint`` (H, W) {0, 1} along its heading, within +-``MAX_SPEED_MPS * t``,
    that maximises the mean of ``prob`` (K, H, W) over the shifted footprint; speed ``s / t``.
    Searching along the heading only leaves out the other cars and the roadside beside the lane."""
    rows, cols = np.nonzero(footprint)
    r0, c0 = rows.min(), cols.min()
    kernel = torch.from_numpy(footprint[r0:rows.max() + 1, c0:cols.max() + 1].astype(np.float32))[None, None]
    score = (torch.nn.functional.conv2d(prob[:, None].float(), kernel)[:, 0] / kernel.sum()).numpy()  # by top-left
    h, w = score.shape[1:]
    speed, best = np.zeros(len(prob)), np.zeros(len(prob))
    for k, t in enumerate(steps_s):  # K steps of one vehicle: a line of candidate shifts each
        n = int(np.ceil(2 * MAX_SPEED_MPS * t / resolution_m))
        s = np.arange(-n, n + 1) * resolution_m / 2  # half-cell shifts, 0 among them
        dr, dc = -s * np.cos(heading) / resolution_m, -s * np.sin(heading) / resolution_m  # rows grow to -x, columns to -y
        r, c = r0 + np.round(dr).astype(int), c0 + np.round(dc).astype(int)
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        vals = np.full(len(s), -np.inf)
        vals[ok] = score[k, r[ok], c[ok]]
        # shifts that round to the same cell tie: the one nearest the cell's centre wins
        off_centre = np.hypot(dr - np.round(dr), dc - np.round(dc))
        i = int(np.argmax(vals - 1e-6 * off_centre))
        speed[k], best[k] = s[i] / t, vals[i]
    return speed, best


def flow_velocity(prev: np.ndarray, last: np.ndarray, cells: np.ndarray, resolution_m: float,
                  frame_dt_s: float) -> np.ndarray:
    """(2,) m/s ``[vx, vy]`` in the grid's frame: the mean optical-flow motion (Farneback, the
    motion prior's) of the ``cells`` (H, W) bool of ``last`` from ``prev`` one frame earlier."""
    from ..perception.motion import backward_flow

    d = -backward_flow(prev, last, "farneback")[cells].mean(0)  # (cols, rows) cells a frame, forward in time
    return np.array([-d[1], -d[0]]) * resolution_m / frame_dt_s  # rows grow to -x, columns to -y


def select_pairs(dataset, *, per_bin: int, seed: int = 0) -> list[tuple[int, int, float]]:
    """(window, vehicle, age_s) triples of ``dataset``'s windows: up to ``per_bin`` per age bin,
    drawn without replacement (seeded)."""
    from ..data.dataset import TICK_DT_S

    by_bin: list[list] = [[] for _ in AGE_BINS_S[:-1]]
    index = np.asarray(dataset.index)
    for shard_i in np.unique(index[:, 0]):
        shard = dataset._shard(int(shard_i))
        states, agents = np.asarray(shard.arrays["states"], np.float64), np.asarray(shard.arrays["agents"], np.float64)
        for ep_i, e in enumerate(shard.meta["episodes"]):
            rows = np.nonzero((index[:, 0] == shard_i) & (index[:, 2] == ep_i))[0]
            if len(rows) == 0:
                continue
            sl = slice(e["start"], e["start"] + e["length"])
            age = ages_on_grid(states[sl], agents[sl], dataset.grid, TICK_DT_S)
            a = age[index[rows, 1] - e["start"]]  # (windows, M)
            w, m = np.nonzero(np.isfinite(a))
            b = np.digitize(a[w, m], AGE_BINS_S[1:-1])
            for j in range(len(by_bin)):
                sel = b == j
                by_bin[j].extend(zip(rows[w[sel]].tolist(), m[sel].tolist(), a[w[sel], m[sel]].tolist()))
    rng = np.random.default_rng(seed)
    out = []
    for pairs in by_bin:
        take = rng.choice(len(pairs), size=min(per_bin, len(pairs)), replace=False) if pairs else []
        out.extend(pairs[i] for i in sorted(take))
    return out


def measure(module, dataset, *, per_bin: int, threshold: float, seed: int = 0, progress: bool = True) -> dict:
    """``entering.json``'s contents: one row per (window, vehicle) and a summary per age bin."""
    from tqdm import tqdm

    from ..data.dataset import to_frame
    from ..data.privileged import box_corners, shard_body
    from ..perception import rasterise_footprints
    from ..data.dataset import TICK_DT_S
    from ..data.format import unpack_grids
    from ..perception import warp_grids
    from ..perception.motion import constant_velocity

    pairs = select_pairs(dataset, per_bin=per_bin, seed=seed)
    k, dt = module.k, float(module.hparams.frame_dt_s)
    steps = (np.arange(k) + 1) * dt
    stride = dataset.stride
    res = dataset.grid.resolution_m
    windows = sorted({w for w, _, _ in pairs})
    rows = []
    module.eval()
    for w in tqdm(windows, desc="entering cars", unit="window", disable=not progress):
        item = dataset.compute(w)
        batch = {key: v[None] for key, v in item.items()}
        with torch.no_grad():
            prob = torch.sigmoid(module.losses(batch)["_logits"])[0]  # (K, H, W)
        past = item["past_grids"].numpy()
        cv = torch.from_numpy(constant_velocity(past, k, "farneback").astype(np.float32))
        static = (item["future_grids"] > 0.5) & (item["future_moving"] <= 0.5)
        shard_i, t, _ = (int(v) for v in dataset.index[w])
        shard = dataset._shard(shard_i)
        agents = np.asarray(shard.arrays["agents"], np.float64)
        anchor = np.asarray(shard.arrays["states"][t], np.float64)[[0, 1, 3]]
        body = shard_body(shard.meta)
        recent = {gap: warp_grids(unpack_grids(np.asarray(shard.arrays["grids"][t - gap:t - gap + 1]), dataset.grid.cells),
                                  np.asarray(shard.arrays["states"][t - gap:t - gap + 1], np.float64)[:, [0, 1, 3]],
                                  anchor, dataset.grid)[0] for gap in FLOW_GAPS_TICKS}
        for _, m, age in (p for p in pairs if p[0] == w):
            now = agents[t, m]
            future = agents[t + stride * (np.arange(k) + 1), m]
            if not np.all(np.isfinite(future)):
                continue
            fp_now = rasterise_footprints(box_corners(now[None], body), anchor, dataset.grid)
            if fp_now.sum() == 0:
                continue
            seen = (past[-1] > 0.5) & (fp_now > 0)
            local = to_frame(np.vstack([now, future]), anchor)  # anchor frame; rows are world motion
            true_v = (local[1:, :2] - local[0, :2]) / steps[:, None]  # (K, 2) m/s
            heading = np.array([np.cos(local[0, 3]), np.sin(local[0, 3])])
            row = {"window": w, "vehicle": m, "age_s": age, "seen_cells": int(seen.sum()),
                   "speed_mps": float(local[0, 2]), "range_m": float(np.hypot(*local[0, :2]))}
            if seen.sum() >= SEEN_CELLS:
                v_flow = flow_velocity(past[-2], past[-1], seen, res, dt)
                row["flow_err_mps"] = float(abs(v_flow @ heading - local[0, 2]))  # along the heading
                for gap in FLOW_GAPS_TICKS:  # the same flow between the newest frame and one gap ticks older
                    v = flow_velocity(recent[gap], past[-1], seen, res, gap * TICK_DT_S)
                    row[f"flow_err_mps@{gap}"] = float(abs(v @ heading - local[0, 2]))
            for name, p in (("model", prob), ("const_vel", cv)):
                masked = p.masked_fill(static, 0.0)
                speed, best_p = implied_speed(masked, fp_now, float(local[0, 3]), steps, res)
                along = true_v @ heading  # (K,) the true mean speed along the present heading
                err = np.abs(speed - along)
                row[f"{name}_speed_err_mps"] = np.where(best_p >= CARRIED_P, err, np.nan).tolist()  # NaN: lost
                fp_fut = np.stack([rasterise_footprints(box_corners(f[None], body), anchor, dataset.grid)
                                   for f in future]).astype(np.float32)  # (K, H, W)
                area = np.maximum(fp_fut.sum((1, 2)), 1)
                pn = p.numpy()
                row[f"{name}_mean_p"] = ((pn * fp_fut).sum((1, 2)) / area).tolist()
                row[f"{name}_kept"] = (((pn > threshold) * fp_fut).sum((1, 2)) / area).tolist()
            rows.append(row)
    return {"steps_s": steps.tolist(), "threshold": threshold, "age_bins_s": [float(b) for b in AGE_BINS_S],
            "summary": summarise(rows, k), "rows": rows}


def summarise(rows: list[dict], k: int) -> list[dict]:
    """Per age bin: counts, the flow's median speed error, each predictor's median implied
    speed error (of the cars it carries), the share it lost and mean probability / share above the threshold on the true footprint."""
    out = []
    for lo, hi in zip(AGE_BINS_S[:-1], AGE_BINS_S[1:]):
        sel = [r for r in rows if lo <= r["age_s"] < hi]
        seen = [r for r in sel if "flow_err_mps" in r]
        s = {"age_s": [lo, hi if np.isfinite(hi) else None], "vehicles": len(sel), "seen": len(seen),
             "speed_mps": float(np.median([r["speed_mps"] for r in sel])) if sel else None,
             "flow_err_mps": float(np.median([r["flow_err_mps"] for r in seen])) if seen else None,
             **{f"flow_err_mps@{g}": float(np.median([r[f"flow_err_mps@{g}"] for r in seen])) if seen else None
                for g in FLOW_GAPS_TICKS}}
        for name in ("model", "const_vel"):
            err = np.asarray([r[f"{name}_speed_err_mps"] for r in seen], float).reshape(len(seen), -1)
            s[f"{name}_lost"] = np.isnan(err).mean(0).tolist() if seen else None
            s[f"{name}_speed_err_mps"] = [float(np.median(e[np.isfinite(e)])) if np.isfinite(e).any() else None
                                        for e in err.T] if seen else None
            for key in ("mean_p", "kept"):
                s[f"{name}_{key}"] = np.mean([r[f"{name}_{key}"] for r in seen], 0).tolist() if seen else None
        out.append(s)
    return out


def plot(result: dict, path: Path) -> Path:
    """Per age bin: the flow's and the predictors' implied speed errors at the first step, and
    the predictors' mean probability on the true footprint per step."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    summary = [s for s in result["summary"] if s["seen"]]
    labels = [f"{s['age_s'][0]:g}-{s['age_s'][1]:g} s" if s["age_s"][1] else f">= {s['age_s'][0]:g} s"
              for s in summary]
    x = np.arange(len(summary))
    for i, (key, name) in enumerate((("flow_err_mps", "flow (2 newest frames)"),
                                     ("model_speed_err_mps", "network, implied at 0.5 s"),
                                     ("const_vel_speed_err_mps", "constant velocity, implied at 0.5 s"))):
        vals = [(s[key] if key == "flow_err_mps" else s[key][0]) or np.nan for s in summary]
        ax1.bar(x + (i - 1) * 0.27, vals, 0.27, label=name)
    ax1.set_xticks(x, [f"{lb}\nn = {s['seen']}\nlost {s['model_lost'][0]:.0%} / {s['const_vel_lost'][0]:.0%}"
                        for lb, s in zip(labels, summary)], fontsize=8)
    ax1.set(
            xlabel="time on the grid (lost: network / constant velocity)", ylabel="median speed error along the heading (m/s)", title="speed of seen cars")
    ax1.legend(fontsize=8)
    steps = result["steps_s"]
    for s, lb in zip(summary, labels):
        line = ax2.plot(steps, s["model_mean_p"], "-o", label=f"network, {lb}")
        ax2.plot(steps, s["const_vel_mean_p"], "--", color=line[0].get_color(), label=f"constant velocity, {lb}")
    ax2.axhline(result["threshold"], color="tab:red", lw=1, ls=":", label="planner threshold")
    ax2.set(xlabel="seconds ahead", ylabel="mean p on the car's true footprint", ylim=(0, 1),
            title="how much of the car is predicted")
    ax2.legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=110, facecolor="white")
    return path


def main(argv=None) -> dict:
    from .. import weights
    from ..data.dataset import open_splits
    from ..data.generate import cache_root
    from ..planning import TemporalConfig
    from ..weights import DEFAULT_MODEL
    from .system import ObserveNetModule

    p = argparse.ArgumentParser(prog="python -m observenet.model.entering", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=DEFAULT_MODEL, help=f"a shipped name or a Lightning checkpoint (default {DEFAULT_MODEL})")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="a format-2 dataset (default: the dataset digest 'ccde223a5366' of the default config)")
    p.add_argument("--per-bin", type=int, default=150, help="vehicles drawn per age bin (default 150)")
    p.add_argument("--out", type=Path, default=Path("outputs/entering"))
    a = p.parse_args(argv)
    if a.per_bin < 1:
        p.error(f"--per-bin must be >= 1, got {a.per_bin}")
    module = ObserveNetModule.load(a.model)
    data_dir = a.data_dir
    if data_dir is None:
        from ..config import DataConfig
        from ..training import _generation_spec
        import dataclasses
        data_dir = cache_root() / "datasets" / _generation_spec(dataclasses.asdict(DataConfig())).digest()
    hp = module.hparams
    test = open_splits(data_dir, grid=module.grid, tau_i=int(hp.tau_i), horizon_s=float(hp.horizon_s),
                       frame_dt_s=float(hp.frame_dt_s), motion_prior=bool(module.net_config.motion_prior),
                       prior_flow=str(module.net_config.prior_flow), prior_gap_s=module.net_config.prior_gap_s,
                       with_moving=True, with_privileged=True)["test"]
    result = measure(module, test, per_bin=a.per_bin, threshold=TemporalConfig().predicted_occupied_threshold)
    result.update(model_name=str(a.model), data_dir=str(data_dir))
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "entering.json").write_text(json.dumps(result, indent=1))
    print(f"entering: {plot(result, a.out / 'entering.png')} and {a.out / 'entering.json'}")
    def f(v, spec=".2f"):
        return "-" if v is None else format(v, spec)
    for s in result["summary"]:
        if not s["seen"]:
            continue
        print(f"age {s['age_s']}: {s['vehicles']} vehicles, {s['seen']} seen, median speed {s['speed_mps']:.1f} m/s; "
              f"flow's speed error {f(s['flow_err_mps'])} m/s (frames 0.5 s apart), "
              + ", ".join(f"{f(s[f'flow_err_mps@{g}'])} m/s ({g / 10:g} s)" for g in FLOW_GAPS_TICKS))
        for name in ("model", "const_vel"):
            print(f"  {name:>9}: implied speed error at 0.5 / 1 s {f(s[name + '_speed_err_mps'][0])} / "
                  f"{f(s[name + '_speed_err_mps'][1])} m/s, lost {f(s[name + '_lost'][0], '.0%')} / "
                  f"{f(s[name + '_lost'][1], '.0%')}; mean p on the car at 0.5 / 1 / 2 s "
                  + " / ".join(f(s[name + "_mean_p"][j]) for j in (0, 1, 3) if j < len(s[name + "_mean_p"])))
    return result


__all__ = ["AGE_BINS_S", "ages_on_grid", "flow_velocity", "implied_speed", "main", "measure", "select_pairs"]


if __name__ == "__main__":
    main()
