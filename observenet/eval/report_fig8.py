"""The paper's Fig. 8 of an evaluation directory: per-step e_ct, e_phi, e_a and e_delta of one
scenario, mean and std over the seeds, one colour per driver (``DIR/fig8_<scenario>.png``).

matplotlib is imported inside the plotting function and draws on a bare ``Figure`` with the Agg
canvas (no pyplot: the process-wide backend is left alone), as sim_pybullet.plot does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .report_aggregate import order_drivers
from .report_series import driver_colour, load_series

# (series key, y-axis label), one panel each, top to bottom
FIG8_PANELS = (("e_ct", "e_ct [m] (signed)"), ("e_phi", "e_phi [rad] (eq. 10, signed)"),
               ("e_a", "e_a = |Δa| [m/s²]"), ("e_delta", "e_δ = |Δδ| [rad]"))


def _stack(series: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tick mean, std and count over the series still running at each tick (nan-padded)."""
    n = max((len(s) for s in series), default=0)
    a = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        a[i, :len(s)] = np.asarray(s, float).ravel()
    cnt = np.isfinite(a).sum(0)
    with np.errstate(invalid="ignore"):
        mean = np.where(cnt > 0, np.nansum(a, 0) / np.maximum(cnt, 1), np.nan)
        var = np.where(cnt > 0, np.nansum((a - mean) ** 2, 0) / np.maximum(cnt, 1), np.nan)
    return mean, np.sqrt(var), cnt


def plot_fig8(dir: str | Path, scenario: str) -> Path:
    """The paper's Fig. 8 for one scenario: e_ct, e_phi, e_a, e_delta per time step, the mean
    (line) and ± std (band) over the seeds, one colour per driver. Episodes have different lengths:
    they are aligned on the tick index and each tick averages the episodes still running then.
    Error episodes are left out. Writes ``DIR/fig8_<scenario>.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    d = Path(dir)
    eps = load_series(d, scenario, include_errors=False)
    if not eps:
        raise FileNotFoundError(f"no series for scenario {scenario!r} under {d / 'series'}")
    drivers = order_drivers(r["driver"] for r, _ in eps)
    dts = [float(np.median(np.diff(z["t_s"]))) for _, z in eps if "t_s" in z and len(z["t_s"]) > 1]
    dt = float(np.median(dts)) if dts else None
    fig = Figure(figsize=(9.0, 10.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(FIG8_PANELS), 1, sharex=True)
    for ax, (key, label) in zip(axes, FIG8_PANELS):
        for drv in drivers:
            ser = [z[key] for r, z in eps if r["driver"] == drv and key in z]
            if not ser:
                continue
            mean, std, _ = _stack(ser)
            k = np.arange(len(mean))
            col = driver_colour(drv, drivers)
            ax.plot(k, mean, color=col, lw=1.4, label=f"{drv} ({len(ser)} episodes)")
            ax.fill_between(k, mean - std, mean + std, color=col, alpha=0.2, lw=0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    tick = f" (Δt = {dt:g} s)" if dt else ""
    axes[-1].set_xlabel(f"time step{tick}: mean ± std over the episodes still running at each step")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{scenario}: per-step metrics, mean (line) and std (band) over seeds", fontsize=11)
    path = d / f"fig8_{scenario}.png"
    fig.savefig(path, dpi=100, facecolor="white")
    return path



__all__ = ["FIG8_PANELS", "plot_fig8"]
