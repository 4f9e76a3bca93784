"""Prediction metrics per future step and the two baselines they are read against.

Occupied-cell metrics threshold the predicted probability at 0.5 and are micro-averaged:
intersections, unions and errors are summed over every window before the ratio, so empty
windows do not count as perfect. The *dynamic* variants restrict prediction and target to the
cells that the dataset's moving-object layer marks or that the static scene leaves free, i.e.
they drop the target's static occupied cells (walls, parked cars), which copy-last gets right
for free.

Baselines, on the same windows:
  copy_last: every future frame is the newest past frame;
  const_vel: OpenCV Farneback dense flow between the two newest past frames, each occupied cell
    of the newest frame carried ``k`` flow displacements ahead (forward splatting, so a moving
    car keeps its shape instead of smearing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..perception.motion import constant_velocity, constant_velocity_batch

METRICS = ("mse", "iou", "f1", "dyn_iou", "dyn_f1")
THRESHOLD = 0.5


@dataclass
class StepAccumulator:
    """Sums per future step over batches: ``update`` then ``compute`` -> {metric: [K floats]}."""

    k: int
    sums: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = ("sq_err", "cells", "tp", "fp", "fn", "dyn_tp", "dyn_fp", "dyn_fn")
        self.sums = {n: torch.zeros(self.k, dtype=torch.float64) for n in names}

    @torch.no_grad()
    def update(self, prob: torch.Tensor, target: torch.Tensor, moving: torch.Tensor) -> None:
        """prob, target, moving: (B, K, H, W); target and moving in {0, 1}, moving <= target."""
        prob, target, moving = prob.float().cpu(), target.float().cpu(), moving.float().cpu()
        dims = (0, 2, 3)
        s = self.sums
        s["sq_err"] += ((prob - target) ** 2).sum(dims).double()
        s["cells"] += float(target[:, 0].numel())
        pred = prob > THRESHOLD
        tgt = target > 0.5
        s["tp"] += (pred & tgt).sum(dims).double()
        s["fp"] += (pred & ~tgt).sum(dims).double()
        s["fn"] += (~pred & tgt).sum(dims).double()
        mov = moving > 0.5
        keep = mov | ~tgt  # moving cells and cells the static scene leaves free
        pd = pred & keep
        s["dyn_tp"] += (pd & mov).sum(dims).double()
        s["dyn_fp"] += (pd & ~mov).sum(dims).double()
        s["dyn_fn"] += (~pd & mov).sum(dims).double()

    def compute(self) -> dict[str, list[float]]:
        s = self.sums

        def ratio(a, b):
            return torch.where(b > 0, a / b.clamp(min=1), torch.full_like(a, float("nan")))
        out = {
            "mse": ratio(s["sq_err"], s["cells"]),
            "iou": ratio(s["tp"], s["tp"] + s["fp"] + s["fn"]),
            "f1": ratio(2 * s["tp"], 2 * s["tp"] + s["fp"] + s["fn"]),
            "dyn_iou": ratio(s["dyn_tp"], s["dyn_tp"] + s["dyn_fp"] + s["dyn_fn"]),
            "dyn_f1": ratio(2 * s["dyn_tp"], 2 * s["dyn_tp"] + s["dyn_fp"] + s["dyn_fn"]),
        }
        return {k: [float(x) for x in v] for k, v in out.items()}


def copy_last(past_grids: torch.Tensor, k: int) -> torch.Tensor:
    """(B, T, H, W) -> (B, K, H, W): the newest frame repeated."""
    return past_grids[:, -1:].expand(-1, k, -1, -1)


def steps_s(k: int, frame_dt_s: float) -> list[float]:
    return [round((i + 1) * frame_dt_s, 6) for i in range(k)]


def step_key(t_s: float) -> str:
    """0.5 -> '0.5s', 1.0 -> '1s' (log keys such as ``test/dyn_iou@1s``)."""
    return f"{t_s:g}s"


__all__ = ["METRICS", "StepAccumulator", "constant_velocity", "constant_velocity_batch", "copy_last",
           "step_key", "steps_s"]
