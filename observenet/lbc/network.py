"""The waypoint network of Learning by Cheating (Chen et al., CoRL 2019), on the ObserveNet grid.

LBC's teacher and student share one architecture: a convolutional encoder of a bird's-eye
image, the ego speed joined to its features, and a decoder to one heatmap per future waypoint;
a spatial soft-argmax turns each heatmap into a position (the expectation over its cells), so
the waypoints are differentiable and sub-cell. Here the image is the 128 x 128 grid at 0.8 m:
the privileged view for the teacher (``observenet.data.privileged``), the warped lidar history
and the route for the student (ObserveNet's own inputs). LBC conditions on a high-level command
with one head per command; the route raster carries that here, so there is one head.

Shapes: image (B, C, H, W), speed (B,) m/s -> waypoints (B, W, 2) ``[x, y]`` m in the ego frame,
heatmaps (B, W, H/2, W/2) logits.

The straight-on prior (``prior_sigma_m``): each heatmap's logits get a Gaussian log-prior centred
where driving straight on at the present speed would be at that waypoint's time, ``sigma`` wide
at the last waypoint. With ``prior_sigma_grows`` the earlier waypoints' widths shrink with their
time (``sigma * t_k / t_last``, at least ``PRIOR_SIGMA_FLOOR_M``): a logit slope of ``g`` per metre
moves a heatmap's expectation by about ``sigma^2 g``, and 0.5 s of driving rarely leaves straight
on by more than a metre, where a lane change in 2.5 s leaves it by 3.5 m. On the 90K dataset
this lowered the 2.0 s and 2.5 s waypoints' validation errors below driving straight on's
(docs/experiments/2026-12-25-lbc-90k-teacher.md).
An untrained network's soft-argmax then starts at that baseline instead of at the grid's centre
(the mean of a near-uniform softmax over the whole 102 m grid), and learns the corrections: the
first teachers without it ended far worse than the baseline they had to beat
(docs/experiments/2026-12-21-lbc-first-pieces.md). None: no prior (LBC's plain heatmaps).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..perception import GridSpec

SPEED_SCALE_MPS = 10.0  # the speed channel is v / this
STRAIGHT_PRIOR_SIGMA_M = 4.0  # the straight-on prior's width at the last waypoint: a lane change is 3.5 m
# the narrowest width: on the 1.6 m heatmap cells a Gaussian this wide has its expectation within
# 4 mm of its centre (0.8 m: 36 mm, 0.6 m: 0.18 m)
PRIOR_SIGMA_FLOOR_M = 1.0


@dataclass(frozen=True)
class WaypointNetConfig:
    in_channels: int
    waypoints: int = 5
    channels: tuple[int, ...] = (32, 64, 96)  # encoder widths, each a stride-2 stage
    grid: GridSpec = GridSpec()
    frame_dt_s: float = 0.5  # waypoint k is (k + 1) frame_dt_s ahead
    prior_sigma_m: float | None = STRAIGHT_PRIOR_SIGMA_M
    prior_sigma_grows: bool = True  # the earlier waypoints' priors narrower, in proportion to their time


def _stage(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SpatialSoftArgmax(nn.Module):
    """(B, W, h, w) logits -> (B, W, 2) expected ego-frame ``[x, y]`` of the cells' centres
    under each map's softmax: the h x w cells tile the grid's extent."""

    def __init__(self, grid: GridSpec, h: int, w: int):
        super().__init__()
        scale = grid.cells / h  # ObserveNet cells per heatmap cell
        rows = (torch.arange(h, dtype=torch.float32) + 0.5) * scale - 0.5  # heatmap centres in grid pixels
        cols = (torch.arange(w, dtype=torch.float32) + 0.5) * scale - 0.5
        r = grid.resolution_m
        self.register_buffer("x", grid.x_max_m - (rows + 0.5) * r)  # row 0 is the front edge
        self.register_buffer("y", grid.y_max_m - (cols + 0.5) * r)  # column 0 the left edge

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        b, k, h, w = logits.shape
        p = torch.softmax(logits.reshape(b, k, h * w), -1).reshape(b, k, h, w)
        x = (p.sum(3) * self.x).sum(2)
        y = (p.sum(2) * self.y).sum(2)
        return torch.stack([x, y], -1)


class WaypointNet(nn.Module):
    def __init__(self, config: WaypointNetConfig):
        super().__init__()
        self.config = config
        ch = config.channels
        stages, cin = [], config.in_channels + 1  # + the speed channel
        for c in ch:
            stages.append(_stage(cin, c, 2))
            cin = c
        self.encoder = nn.Sequential(*stages)
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(cin + 1, ch[-2], 4, 2, 1), nn.BatchNorm2d(ch[-2]), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(ch[-2], ch[0], 4, 2, 1), nn.BatchNorm2d(ch[0]), nn.ReLU(inplace=True),
            nn.Conv2d(ch[0], config.waypoints, 1))
        cells = config.grid.cells
        down = 2 ** (len(ch) - 2)  # the decoder gives back two of the encoder's halvings
        self.softargmax = SpatialSoftArgmax(config.grid, cells // down, cells // down)

    def forward(self, image: torch.Tensor, speed_mps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C, H, W), (B,) -> waypoints (B, W, 2) m, heatmap logits (B, W, h, w)."""
        b, _, h, w = image.shape
        v = (speed_mps / SPEED_SCALE_MPS).reshape(b, 1, 1, 1)
        f = self.encoder(torch.cat([image, v.expand(b, 1, h, w)], 1))
        f = torch.cat([f, v.expand(b, 1, *f.shape[2:])], 1)
        logits = self.decoder(f)
        if self.config.prior_sigma_m is not None:
            logits = logits + self.straight_prior(speed_mps)
        return self.softargmax(logits), logits

    def straight_prior(self, speed_mps: torch.Tensor) -> torch.Tensor:
        """(B,) -> (B, W, h, w) log-prior: -d^2 / (2 sigma_k^2), d the distance of each heatmap cell
        from straight on at the present speed at waypoint k's time."""
        sm = self.softargmax
        t = self.waypoint_times_s(speed_mps.device)
        ahead = self.straight_on(speed_mps)[..., 0]  # (B, W) m along +x
        dx2 = (sm.x[None, None, :] - ahead[..., None]) ** 2  # (B, W, h)
        d2 = dx2[..., None] + (sm.y ** 2)[None, None, None, :]  # (B, W, h, w)
        return -d2 / (2 * self.prior_sigmas_m(t)[None, :, None, None] ** 2)

    def waypoint_times_s(self, device=None) -> torch.Tensor:
        """(W,) each waypoint's time ahead: (k + 1) frame_dt_s."""
        return torch.arange(1, self.config.waypoints + 1, device=device) * self.config.frame_dt_s

    def straight_on(self, speed_mps: torch.Tensor) -> torch.Tensor:
        """(B,) -> (B, W, 2) ego-frame waypoints of driving straight on at the present speed (the
        prior's centres, and the baseline the waypoints are measured against)."""
        ahead = speed_mps[:, None] * self.waypoint_times_s(speed_mps.device)
        return torch.stack([ahead, torch.zeros_like(ahead)], -1)

    def prior_sigmas_m(self, t_s: torch.Tensor) -> torch.Tensor:
        """(W,) waypoint times -> (W,) the prior's width at each."""
        sigma = self.config.prior_sigma_m
        if not self.config.prior_sigma_grows:
            return torch.full_like(t_s, sigma)
        return (sigma * t_s / t_s[-1]).clamp(min=min(PRIOR_SIGMA_FLOOR_M, sigma))


__all__ = ["PRIOR_SIGMA_FLOOR_M", "SPEED_SCALE_MPS", "STRAIGHT_PRIOR_SIGMA_M", "SpatialSoftArgmax", "WaypointNet", "WaypointNetConfig"]
