"""Figures of prediction quality: predicted vs ground-truth grids (the paper's Fig. 6) and
metrics against the horizon for the model and both baselines."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..perception import GridSpec  # noqa: E402

_CURVE_METRICS = ("mse", "iou", "dyn_iou", "dyn_f1")
_STYLES = {"model": ("tab:red", "ObserveNet"), "copy_last": ("tab:gray", "copy last"),
           "const_vel": ("tab:blue", "constant velocity")}


def plot_horizon_curves(result: dict):
    """``prediction_metrics.json`` contents -> a figure with one panel per metric."""
    fig, axes = plt.subplots(1, len(_CURVE_METRICS), figsize=(4 * len(_CURVE_METRICS), 3.2))
    t = result["steps_s"]
    for ax, metric in zip(axes, _CURVE_METRICS):
        for name, (color, label) in _STYLES.items():
            if name in result and metric in result[name]:
                ax.plot(t, result[name][metric], "o-", color=color, label=label, ms=3)
        ax.set_xlabel("prediction horizon [s]")
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    return fig


def plot_prediction(example: dict, grid: GridSpec, steps_s: list[float], planned_xy: np.ndarray | None = None):
    """One window: newest input frame, then three future steps (first, middle, last) with the
    prediction (red), the ground truth (white; moving cells green), the reference route (blue),
    predicted and true ego positions, and ``planned_xy`` (N, 2) ego-frame metres when given."""
    k = len(steps_s)
    picks = sorted({0, k // 2, k - 1}) if k > 1 else [0]
    fig, axes = plt.subplots(1, 1 + len(picks), figsize=(3.6 * (1 + len(picks)), 3.8))
    extent = (grid.y_max_m, grid.y_max_m - grid.size_m, grid.x_max_m - grid.size_m, grid.x_max_m)
    route = example["route"].numpy()

    def to_plot(xy):  # ego (x forward, y left) -> plot axes (y to the left, x up)
        return xy[..., 1], xy[..., 0]

    def base(ax, img_rgb, title):
        ax.imshow(img_rgb, extent=extent, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("y [m] (left +)")
        ax.plot(0, 0, marker=(3, 0, 0), color="yellow", ms=8)

    newest = example["past_grids"][-1].numpy()
    rgb = np.zeros((*newest.shape, 3))
    rgb[..., :] = newest[..., None] * 0.9
    rgb[..., 2] = np.maximum(rgb[..., 2], route * 0.8)
    base(axes[0], rgb, "input frame t")
    axes[0].set_ylabel("x [m] (forward +)")
    truth_states = example["future_states"].numpy()
    pred_states = example["pred_states"].numpy()
    for ax, i in zip(axes[1:], picks):
        truth = example["future_grids"][i].numpy()
        prob = example["prob"][i].numpy()
        moving = example.get("future_moving")
        rgb = np.zeros((*truth.shape, 3))
        rgb[..., :] = truth[..., None] * 0.85
        if moving is not None:
            m = moving[i].numpy() > 0.5
            rgb[m] = (0.1, 0.9, 0.1)
        rgb[..., 2] = np.maximum(rgb[..., 2], route * 0.6)
        rgb[..., 0] = np.maximum(rgb[..., 0], prob)
        base(ax, rgb, f"t + {steps_s[i]:g} s: prediction (red) vs truth")
        ax.plot(*to_plot(truth_states[: i + 1, :2]), "w.-", lw=1, ms=3, label="true ego")
        ax.plot(*to_plot(pred_states[: i + 1, :2]), "r.-", lw=1, ms=3, label="predicted ego")
        if planned_xy is not None:
            ax.plot(*to_plot(np.asarray(planned_xy)), "c-", lw=1.5, label="planned")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig
