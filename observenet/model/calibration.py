"""How far the predicted occupancy probabilities can be taken at their word: reliability per
future step, on moving-object cells and on static cells, beside the planner's threshold.

``python -m observenet.model.calibration [--model h5s] [--windows 400] [--out DIR]`` runs the
model and the constant-velocity baseline on test-split windows of the model's dataset and
writes ``calibration.json`` and ``calibration.png`` to ``DIR``. ``--data-dir D --split all``
reads every window of another dataset instead, e.g. one that the closed-loop planner drove
(``python -m observenet.data.generate driver=observenet ckpt=h5s``): the covariate shift.
``calibration.json`` also holds the prediction metrics of those windows (``prediction_metrics``,
the layout of ``prediction_metrics.json``: model, copy-last and constant velocity).

Two cell domains per future step, from the dataset's moving-object layer of the target frame:

- *dynamic*: the cells the static scene leaves free (free, or occupied by a moving object); the
  outcome is "a moving object is here". This is where a car's predicted future lives.
- *open*: the dynamic cells at least ``OPEN_MARGIN_CELLS`` from every static occupied cell, so
  that the blur of walls and the roadside into the free space next to them is left out: what
  remains high there is a car that is not there (a phantom);
- *static*: the cells no moving object occupies; the outcome is "occupied" (walls, parked cars,
  the roadside).

Per step and domain: a reliability curve (the mean predicted probability and the observed
frequency in each of ``bins`` equal-width probability bins, with the cell counts), and, on the
cells a moving object does occupy, the mean probability the predictor gives them and the
fraction above ``threshold`` (the temporal planner's ``predicted_occupied_threshold``): how much
of a predicted car survives the planner's cut. The expected calibration error (ECE) weighs
each bin's |frequency - mean probability| by its share of the domain's cells.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

DOMAINS = ("dynamic", "open", "static")
OPEN_MARGIN_CELLS = 2  # "open": dynamic cells this far (Chebyshev) from every static occupied cell


@dataclass
class Reliability:
    """Sums per (step, domain, bin) over batches: ``update`` then ``compute``."""

    k: int
    bins: int = 10
    threshold: float = 0.3
    sums: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        shape = (self.k, len(DOMAINS), self.bins)
        self.sums = {"n": np.zeros(shape), "p": np.zeros(shape), "hit": np.zeros(shape),
                     "car_n": np.zeros(self.k), "car_p": np.zeros(self.k), "car_kept": np.zeros(self.k)}

    @torch.no_grad()
    def update(self, prob: torch.Tensor, target: torch.Tensor, moving: torch.Tensor) -> None:
        """prob, target, moving: (B, K, H, W); target and moving in {0, 1}, moving <= target."""
        static = ((target > 0.5) & (moving <= 0.5)).float().flatten(0, 1)[:, None]
        r = OPEN_MARGIN_CELLS
        near = torch.nn.functional.max_pool2d(static, 2 * r + 1, stride=1, padding=r)[:, 0] > 0
        near = near.reshape(target.shape).transpose(0, 1).reshape(self.k, -1)
        prob = prob.float().clamp(0, 1).transpose(0, 1).reshape(self.k, -1)
        tgt = target.transpose(0, 1).reshape(self.k, -1) > 0.5
        mov = moving.transpose(0, 1).reshape(self.k, -1) > 0.5
        b = (prob * self.bins).long().clamp(max=self.bins - 1)
        s = self.sums
        for d, (keep, hit) in enumerate(((mov | ~tgt, mov), ((mov | ~tgt) & ~near, mov), (~mov, tgt))):
            for j in range(self.k):  # K steps: the cells of each are one vectorised bincount
                bj = b[j][keep[j]]
                s["n"][j, d] += torch.bincount(bj, minlength=self.bins).numpy()
                s["p"][j, d] += torch.bincount(bj, weights=prob[j][keep[j]].double(), minlength=self.bins).numpy()
                s["hit"][j, d] += torch.bincount(bj, weights=hit[j][keep[j]].double(), minlength=self.bins).numpy()
        s["car_n"] += mov.sum(1).double().numpy()
        s["car_p"] += (prob * mov).sum(1).double().numpy()
        s["car_kept"] += ((prob > self.threshold) & mov).sum(1).double().numpy()

    def compute(self) -> dict:
        s = self.sums
        n = np.maximum(s["n"], 1)
        mean_p, freq = s["p"] / n, s["hit"] / n
        share = s["n"] / np.maximum(s["n"].sum(-1, keepdims=True), 1)
        ece = (share * np.abs(freq - mean_p)).sum(-1)
        out = {"bins": self.bins, "threshold": self.threshold}
        for d, name in enumerate(DOMAINS):
            out[name] = {"mean_p": mean_p[:, d].tolist(), "freq": freq[:, d].tolist(),
                         "cells": s["n"][:, d].tolist(), "ece": ece[:, d].tolist()}
        cars = np.maximum(s["car_n"], 1)
        out["car_mean_p"] = (s["car_p"] / cars).tolist()
        out["car_kept"] = (s["car_kept"] / cars).tolist()
        return out


def measure(module, dataset, *, windows: int, threshold: float, batch_size: int = 16, seed: int = 0,
            progress: bool = True) -> dict:
    """``calibration.json``'s contents for ``module`` and the constant-velocity baseline on
    ``windows`` test windows drawn without replacement (seeded) from ``dataset``."""
    from tqdm import tqdm

    from .metrics import StepAccumulator, constant_velocity_batch, copy_last, steps_s

    idx = np.sort(np.random.default_rng(seed).choice(len(dataset), size=min(windows, len(dataset)), replace=False))
    acc = {"model": Reliability(module.k, threshold=threshold), "const_vel": Reliability(module.k, threshold=threshold)}
    metrics = {name: StepAccumulator(module.k) for name in ("model", "copy_last", "const_vel")}
    module.eval()
    batches = [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    for chunk in tqdm(batches, desc="calibration", unit="batch", disable=not progress):
        items = [dataset[int(i)] for i in chunk]
        batch = {key: torch.stack([torch.as_tensor(it[key]) for it in items]) for key in items[0]}
        with torch.no_grad():
            out = module.losses(batch)
        target, moving, past = batch["future_grids"], batch["future_moving"], batch["past_grids"]
        acc["model"].update(torch.sigmoid(out["_logits"]), target, moving)
        # the baseline is full-resolution Farneback, as in the test metrics, whatever the network's prior uses
        same = ("motion_prior" in batch and module.net_config.prior_flow == "farneback"
                and module.net_config.prior_gap_s is None)
        prior = batch["motion_prior"] if same else constant_velocity_batch(past, module.k, "farneback")
        acc["const_vel"].update(prior, target, moving)
        for name, prob in (("model", torch.sigmoid(out["_logits"])), ("copy_last", copy_last(past, module.k)),
                           ("const_vel", prior)):
            metrics[name].update(prob, target, moving)
    steps = steps_s(module.k, float(module.hparams.frame_dt_s))
    return {"steps_s": steps, "windows": int(len(idx)), **{name: a.compute() for name, a in acc.items()},
            "prediction_metrics": {"steps_s": steps, **{name: m.compute() for name, m in metrics.items()}}}


def plot(result: dict, path: Path, steps_shown_s=(1.0, 2.0, 3.0, 5.0)) -> Path:
    """Reliability curves of the model (solid) and const_vel (dashed) at ``steps_shown_s``, one
    panel per domain, and the car probability per step with the planner's threshold."""
    from matplotlib import colormaps  # noqa: PLC0415
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    steps = result["steps_s"]
    fig = Figure(figsize=(5 * (len(DOMAINS) + 1), 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(DOMAINS) + 1)
    colors = colormaps["viridis"](np.linspace(0, 0.9, len(steps_shown_s)))
    thr = result["model"]["threshold"]
    for ax, domain in zip(axes[:len(DOMAINS)], DOMAINS):
        ax.plot([0, 1], [0, 1], color="0.7", lw=1)
        ax.axvline(thr, color="tab:red", lw=1, ls=":", label=f"planner threshold {thr:g}")
        for c, t in zip(colors, steps_shown_s):
            if t not in steps:
                continue
            j = steps.index(t)
            for name, ls in (("model", "-"), ("const_vel", "--")):
                r = result[name][domain]
                used = np.asarray(r["cells"][j]) > 0
                ax.plot(np.asarray(r["mean_p"][j])[used], np.asarray(r["freq"][j])[used], ls, color=c, marker=".",
                        label=f"{name} {t:g} s (ECE {r['ece'][j]:.3f})")
        ax.set(title=f"{domain} cells", xlabel="predicted probability", ylabel="observed frequency",
               xlim=(0, 1), ylim=(0, 1))
        ax.legend(fontsize=7)
    ax = axes[len(DOMAINS)]
    for name, ls in (("model", "-"), ("const_vel", "--")):
        ax.plot(steps, result[name]["car_mean_p"], ls, marker="o", color="tab:blue", label=f"{name}: mean p on car cells")
        ax.plot(steps, result[name]["car_kept"], ls, marker="s", color="tab:orange",
                label=f"{name}: car cells with p > {thr:g}")
    ax.axhline(thr, color="tab:red", lw=1, ls=":")
    ax.set(title="moving-object cells of the target", xlabel="seconds ahead", ylim=(0, 1))
    ax.legend(fontsize=7)
    fig.suptitle(f"calibration on {result['windows']} test windows")
    fig.savefig(path, dpi=110, facecolor="white")
    return path


def main(argv=None) -> dict:
    from ..data.generate import cache_root
    from ..planning import TemporalConfig
    from ..weights import DEFAULT_MODEL
    from .system import ObserveNetModule

    p = argparse.ArgumentParser(prog="python -m observenet.model.calibration", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=DEFAULT_MODEL, help=f"a shipped name or a Lightning checkpoint (default {DEFAULT_MODEL})")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="the dataset (default: $OBSERVENET_CACHE/datasets/<the model card's data digest>)")
    p.add_argument("--windows", type=int, default=400, help="windows drawn (default 400)")
    p.add_argument("--split", choices=("test", "all"), default="test",
                   help="the test split, or every window (a dataset of other episodes: on-policy data)")
    p.add_argument("--out", type=Path, default=Path("outputs/calibration"))
    a = p.parse_args(argv)
    if a.windows < 1:
        p.error(f"--windows must be >= 1, got {a.windows}")
    module = ObserveNetModule.load(a.model)
    data_dir = a.data_dir
    if data_dir is None:
        from .. import weights
        if not weights.looks_like_name(a.model):
            p.error("--data-dir is needed with a checkpoint path (only shipped models name their dataset)")
        data_dir = cache_root() / "datasets" / weights.read_card(a.model).data_digest
    from ..data.dataset import open_splits
    hp = module.hparams
    splits = open_splits(data_dir, grid=module.grid, tau_i=int(hp.tau_i), horizon_s=float(hp.horizon_s),
                       frame_dt_s=float(hp.frame_dt_s), motion_prior=bool(module.net_config.motion_prior),
                       prior_flow=str(module.net_config.prior_flow), prior_gap_s=module.net_config.prior_gap_s,
                       with_moving=True)
    windows = splits["test"] if a.split == "test" else torch.utils.data.ConcatDataset(list(splits.values()))
    result = measure(module, windows, windows=a.windows, threshold=TemporalConfig().predicted_occupied_threshold)
    result.update(model_name=str(a.model), data_dir=str(data_dir), split=a.split)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "calibration.json").write_text(json.dumps(result, indent=1))
    print(f"calibration: {plot(result, a.out / 'calibration.png')} and {a.out / 'calibration.json'}")
    for name in ("model", "const_vel"):
        r = result[name]
        print(f"{name:>9}: car cells, mean p at " + ", ".join(
            f"{t:g} s {p_:.2f} ({kept:.0%} > {r['threshold']:g})"
            for t, p_, kept in zip(result["steps_s"], r["car_mean_p"], r["car_kept"]) if t in (1.0, 2.0, 3.0, 5.0)))
    pm = result["prediction_metrics"]
    for t in (1.0, 2.0, 3.0, 5.0):
        if t in pm["steps_s"]:
            j = pm["steps_s"].index(t)
            print(f"{t:g} s: MSE {pm['model']['mse'][j]:.5f} ({pm['model']['mse'][j] / pm['copy_last']['mse'][j]:.3f} x "
                  f"copy-last), dynamic IoU {pm['model']['dyn_iou'][j]:.3f} (copy-last "
                  f"{pm['copy_last']['dyn_iou'][j]:.3f}, const_vel {pm['const_vel']['dyn_iou'][j]:.3f})")
    return result


__all__ = ["DOMAINS", "Reliability", "main", "measure", "plot"]


if __name__ == "__main__":
    main()
