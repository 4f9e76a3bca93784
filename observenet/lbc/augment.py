"""LBC's augmentation: the bird's-eye image seen from a slightly shifted and turned ego, with the
target waypoints re-projected into that frame, so the network learns to steer back from where
the expert never was.

A batch's ego frame is moved by ``(dx, dy)`` m and turned by ``dtheta`` rad: a point ``p'`` of
the new frame is ``p = R(dtheta) p' + (dx, dy)`` in the old one. The image is resampled at
``p`` for every cell of the new frame (``grid_sample``, nearest, zeros outside), and the
waypoints become ``p' = R(-dtheta) (p - (dx, dy))``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..perception import GridSpec


def rigid_shift(image: torch.Tensor, waypoints: torch.Tensor, dxy_m: torch.Tensor, dtheta_rad: torch.Tensor,
                grid: GridSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, H, W), (B, W, 2) m, (B, 2) m, (B,) rad -> the image and the waypoints in the
    moved frames."""
    b = image.shape[0]
    c, s = torch.cos(dtheta_rad), torch.sin(dtheta_rad)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (B, 2, 2)
    half = grid.size_m / 2
    centre = image.new_tensor([grid.x_max_m - half, grid.y_max_m - half])
    m = image.new_tensor([[0.0, -1.0], [-1.0, 0.0]]) / half  # ego (x, y) -> grid_sample's (u, v)
    m_inv = torch.linalg.inv(m)
    a = m @ rot @ m_inv
    shift = (m @ ((rot @ centre) + dxy_m - centre).unsqueeze(-1)).squeeze(-1)
    theta = torch.cat([a, shift.unsqueeze(-1)], -1)  # (B, 2, 3): output (u, v) -> input (u, v)
    flow = F.affine_grid(theta, list(image.shape), align_corners=False)
    moved = F.grid_sample(image, flow, mode="nearest", padding_mode="zeros", align_corners=False)
    back = torch.einsum("bji,bwj->bwi", rot, waypoints - dxy_m.reshape(b, 1, 2))  # R^T (p - t)
    return moved, back


def random_shift(image: torch.Tensor, waypoints: torch.Tensor, grid: GridSpec, *, max_shift_m: float,
                 max_rotation_rad: float, generator: torch.Generator | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``rigid_shift`` by a uniform draw per sample: lateral and longitudinal shift within
    ``max_shift_m``, turn within ``max_rotation_rad``."""
    b = image.shape[0]
    u = torch.rand(b, 3, generator=generator, device=image.device) * 2 - 1
    return rigid_shift(image, waypoints, u[:, :2] * max_shift_m, u[:, 2] * max_rotation_rad, grid)


__all__ = ["random_shift", "rigid_shift"]
