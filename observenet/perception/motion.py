"""Constant-velocity extrapolation of occupancy grids: OpenCV Farneback dense flow between the
two newest frames, each occupied cell of the newest frame carried ``k`` flow displacements
ahead (forward splatting, so a moving car keeps its shape instead of smearing).

It is both the ``const_vel`` baseline of the prediction metrics and ObserveNet's motion prior
(``ObserveNetConfig.motion_prior``): one function, so the network's input in training and in the
closed loop is the same extrapolation. ``flow`` picks the dense flow:
  "farneback": Farneback on the full grid (about 3.6 ms on a 128-cell grid, one thread); the
    baseline of the prediction metrics, always, and the default prior;
  "farneback_half": Farneback on the grid at half resolution, flow scaled back up (about 1 ms):
    the option for a tighter ``predict`` budget;
  "dis": OpenCV's DIS flow (ultrafast preset, patches matched down to half resolution; about
    0.8 ms); swapped in at inference (``predict(prior_flow="dis")``) under a model trained with
    the Farneback prior, it predicts as well.
The prior is a network input, so a model is trained with one flow. docs/model.md compares the
flows and says why farneback is the default; the runs behind it are in docs/experiments/.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:  # torch only for the batch helper: FLOWS stays importable by torch-free config checks
    import torch

# Farneback on blurred grids: cars are a few cells wide and move up to ~10 cells per 0.5 s frame,
# so a 3-level pyramid and a 15-cell window are needed to see the motion at all.
_FLOW_BLUR_KSIZE = (5, 5)
_FARNEBACK = dict(pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0)
# at half resolution cars move up to ~5 cells per frame: 2 levels and a 7-cell window suffice
_FARNEBACK_HALF = dict(pyr_scale=0.5, levels=2, winsize=7, iterations=2, poly_n=5, poly_sigma=1.2, flags=0)
# DIS's "ultrafast" preset stops at scale 2 (patches matched on a quarter-resolution grid);
# stopping at scale 1 keeps a car's few cells apart from the wall beside it
_DIS_FINEST_SCALE = 1


def _blurred(grid: np.ndarray, ksize: tuple[int, int], scale: int = 1) -> np.ndarray:
    img = (grid * 255).astype(np.uint8)
    if scale > 1:
        h, w = grid.shape
        img = cv2.resize(img, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(img, ksize, 0)


def _farneback(prev: np.ndarray, last: np.ndarray) -> np.ndarray:
    return cv2.calcOpticalFlowFarneback(_blurred(last, _FLOW_BLUR_KSIZE), _blurred(prev, _FLOW_BLUR_KSIZE),
                                        None, **_FARNEBACK)


def _farneback_half(prev: np.ndarray, last: np.ndarray) -> np.ndarray:
    h, w = last.shape
    back = cv2.calcOpticalFlowFarneback(_blurred(last, (3, 3), 2), _blurred(prev, (3, 3), 2), None, **_FARNEBACK_HALF)
    return 2 * cv2.resize(back, (w, h), interpolation=cv2.INTER_LINEAR)


def _dis(prev: np.ndarray, last: np.ndarray) -> np.ndarray:
    # a new object per call: it costs ~7 us and keeps no state between windows or processes
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    dis.setFinestScale(_DIS_FINEST_SCALE)
    return dis.calc(_blurred(last, _FLOW_BLUR_KSIZE), _blurred(prev, _FLOW_BLUR_KSIZE), None)


_FLOW_FUNCTIONS = {"farneback": _farneback, "farneback_half": _farneback_half, "dis": _dis}
FLOWS = tuple(_FLOW_FUNCTIONS)


def backward_flow(prev: np.ndarray, last: np.ndarray, flow: str = "farneback") -> np.ndarray:
    """(H, W), (H, W) -> (H, W, 2) float32 displacement, in cells, from each cell of ``last`` to
    where it was in ``prev``."""
    if flow not in _FLOW_FUNCTIONS:
        raise ValueError(f"flow={flow!r}: choose from {', '.join(FLOWS)}")
    return _FLOW_FUNCTIONS[flow](prev, last)


def constant_velocity(past_grids: np.ndarray, k: int, flow: str = "farneback", *, recent: np.ndarray | None = None,
                      recent_gap_frames: float = 1.0) -> np.ndarray:
    """(T >= 2, H, W) in {0, 1} -> (K, H, W) uint8: each occupied cell of the newest frame moved
    by ``j`` times its optical-flow displacement per frame for ``j = 1..K``.

    The flow is taken between the two newest frames, one frame apart; with ``recent`` (H, W), a
    lidar frame ``recent_gap_frames`` frames before the newest (e.g. 0.4: 0.2 s at 0.5 s frames),
    warped into the newest one's ego frame, it is taken from that frame instead and scaled by
    ``1 / recent_gap_frames``: a car closing at 20 m/s moves 5 cells in 0.2 s, where the flow
    between frames 12.5 cells apart loses it (docs/experiments/2026-12-21-earning-its-place-diagnoses.md)."""
    prev, last = (past_grids[-2], past_grids[-1]) if recent is None else (recent, past_grids[-1])
    if not recent_gap_frames > 0:
        raise ValueError(f"recent_gap_frames={recent_gap_frames!r} must be > 0")
    h, w = last.shape
    back = backward_flow(prev, last, flow)  # last -> prev, at last's cells
    rows, cols = np.nonzero(last > 0.5)
    out = np.zeros((k, h, w), np.uint8)
    if len(rows) == 0:
        return out
    vel = -back[rows, cols] / (1.0 if recent is None else recent_gap_frames)  # (N, 2) cells per frame, (du, dv)
    j = np.arange(1, k + 1)[:, None]
    u = np.rint(cols[None] + j * vel[None, :, 0]).astype(np.int64)
    v = np.rint(rows[None] + j * vel[None, :, 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    step = np.broadcast_to(np.arange(k)[:, None], u.shape)
    out[step[inside], v[inside], u[inside]] = 1
    return out


def constant_velocity_batch(past_grids: torch.Tensor, k: int, flow: str = "farneback", *,
                            recent: torch.Tensor | None = None, recent_gap_frames: float = 1.0) -> torch.Tensor:
    """(B, T, H, W) [and recent (B, H, W)] -> (B, K, H, W) float."""
    import torch

    g = past_grids.float().cpu().numpy()
    r = [None] * len(g) if recent is None else recent.float().cpu().numpy()
    return torch.from_numpy(np.stack([constant_velocity(x, k, flow, recent=rx, recent_gap_frames=recent_gap_frames)
                                      for x, rx in zip(g, r)]).astype(np.float32))


