"""Constant-velocity extrapolation of occupancy grids: OpenCV Farneback dense flow between the
two newest frames, each occupied cell of the newest frame carried ``k`` flow displacements
ahead (forward splatting, so a moving car keeps its shape instead of smearing).

It is both the ``const_vel`` baseline of the prediction metrics and ObserveNet's motion prior
(``ObserveNetConfig.motion_prior``): one function, so the network's input in training and in the
closed loop is exactly the baseline it is compared with.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

# Farneback on blurred grids: cars are a few cells wide and move up to ~10 cells per 0.5 s frame,
# so a 3-level pyramid and a 15-cell window are needed to see the motion at all.
_FLOW_BLUR_KSIZE = (5, 5)
_FARNEBACK = dict(pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0)


def constant_velocity(past_grids: np.ndarray, k: int) -> np.ndarray:
    """(T >= 2, H, W) in {0, 1} -> (K, H, W) uint8: each occupied cell of the newest frame moved
    by ``j`` times its optical-flow displacement for ``j = 1..K``."""
    prev, last = past_grids[-2], past_grids[-1]
    h, w = last.shape
    a = cv2.GaussianBlur((last * 255).astype(np.uint8), _FLOW_BLUR_KSIZE, 0)
    b = cv2.GaussianBlur((prev * 255).astype(np.uint8), _FLOW_BLUR_KSIZE, 0)
    back = cv2.calcOpticalFlowFarneback(a, b, None, **_FARNEBACK)  # last -> prev, at last's cells
    rows, cols = np.nonzero(last > 0.5)
    out = np.zeros((k, h, w), np.uint8)
    if len(rows) == 0:
        return out
    vel = -back[rows, cols]  # (N, 2) cells per frame, (du, dv)
    j = np.arange(1, k + 1)[:, None]
    u = np.rint(cols[None] + j * vel[None, :, 0]).astype(np.int64)
    v = np.rint(rows[None] + j * vel[None, :, 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    step = np.broadcast_to(np.arange(k)[:, None], u.shape)
    out[step[inside], v[inside], u[inside]] = 1
    return out


def constant_velocity_batch(past_grids: torch.Tensor, k: int) -> torch.Tensor:
    """(B, T, H, W) -> (B, K, H, W) float."""
    g = past_grids.cpu().numpy()
    return torch.from_numpy(np.stack([constant_velocity(x, k) for x in g]).astype(np.float32))


