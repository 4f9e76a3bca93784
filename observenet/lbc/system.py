"""``LBCModule``: Learning by Cheating's teacher and student as one LightningModule.

- ``role="teacher"``: the waypoint network on the privileged view (``batch["privileged"]``,
  ``observenet.data.privileged``), trained with an L1 loss on the expert's future positions.
- ``role="student"``: the same network on ObserveNet's inputs (the warped lidar history and
  the route raster); ``supervision="expert"`` is LBC's phase 0 (the expert's positions),
  ``supervision="teacher"`` its white-box phase 1 (a frozen teacher's waypoints on the same,
  equally augmented, windows). Phase 2 (on-policy, DAgger) is phase 1 on the union of the expert's
  dataset and episodes the student drove (``observenet.lbc.training``).

Batches are ``WindowDataset`` dicts with ``K`` future frames of ``frame_dt_s``: the first
``waypoints`` future ego positions, in the anchor frame, are the expert's waypoints.
Augmentation (training only): every window seen from an ego shifted by up to ``max_shift_m``
and turned by up to ``max_rotation_deg``, the targets re-projected (``observenet.lbc.augment``).
"""

from __future__ import annotations

import math

import lightning as L
import torch

from ..data.privileged import PRIVILEGED_CHANNELS
from ..perception import GridSpec
from .augment import rigid_shift
from .network import STRAIGHT_PRIOR_SIGMA_M, WaypointNet, WaypointNetConfig

ROLES = ("teacher", "student")
SUPERVISIONS = ("expert", "teacher")


def student_image(batch: dict) -> torch.Tensor:
    """(B, tau_i + 1, H, W): the warped lidar history and the route, ObserveNet's inputs."""
    return torch.cat([batch["past_grids"], batch["route"].unsqueeze(1)], 1)


class LBCModule(L.LightningModule):
    def __init__(self, *, role: str = "teacher", supervision: str = "expert", waypoints: int = 5,
                 frame_dt_s: float = 0.5, tau_i: int = 5, grid_size_m: float = 102.4,
                 grid_resolution_m: float = 0.8, channels: tuple[int, ...] = (32, 64, 96), lr: float = 1e-3,
                 max_shift_m: float = 1.0, max_rotation_deg: float = 5.0,
                 prior_sigma_m: float | None = STRAIGHT_PRIOR_SIGMA_M, prior_sigma_grows: bool = True):
        super().__init__()
        if role not in ROLES:
            raise ValueError(f"role={role!r}: choose from {', '.join(ROLES)}")
        if supervision not in SUPERVISIONS or (role == "teacher" and supervision != "expert"):
            raise ValueError(f"supervision={supervision!r}: the teacher learns from the expert; "
                             f"a student from {' or '.join(SUPERVISIONS)}")
        self.save_hyperparameters()
        self.grid = GridSpec(grid_size_m, grid_resolution_m)
        in_channels = len(PRIVILEGED_CHANNELS) if role == "teacher" else tau_i + 1
        self.net = WaypointNet(WaypointNetConfig(in_channels, waypoints, tuple(channels), self.grid, frame_dt_s,
                                                 prior_sigma_m, prior_sigma_grows))
        self.teacher: LBCModule | None = None  # supervision="teacher": set by set_teacher, never trained

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def set_teacher(self, teacher: "LBCModule") -> None:
        if teacher.hparams.role != "teacher" or teacher.hparams.waypoints != self.hparams.waypoints:
            raise ValueError("set_teacher needs a teacher LBCModule with the same number of waypoints")
        teacher.eval().requires_grad_(False)
        object.__setattr__(self, "teacher", teacher)  # not a submodule: outside the state_dict and optimiser

    def image(self, batch: dict) -> torch.Tensor:
        return batch["privileged"] if self.hparams.role == "teacher" else student_image(batch)

    def forward(self, image: torch.Tensor, speed_mps: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W), (B,) -> (B, waypoints, 2) ego-frame positions, m."""
        return self.net(image, speed_mps)[0]

    def _targets_and_inputs(self, batch: dict, augment: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        w = self.hparams.waypoints
        expert = batch["future_states"][:, :w, :2]
        speed = batch["past_states"][:, -1, 2]
        image = self.image(batch)
        if self.hparams.supervision == "teacher" and self.teacher is None:
            raise RuntimeError("supervision='teacher' needs set_teacher(<teacher LBCModule>) before training")
        if augment and (self.hparams.max_shift_m > 0 or self.hparams.max_rotation_deg > 0):
            b = image.shape[0]
            u = torch.rand(b, 3, device=image.device) * 2 - 1
            dxy, dth = u[:, :2] * self.hparams.max_shift_m, u[:, 2] * math.radians(self.hparams.max_rotation_deg)
            image, expert = rigid_shift(image, expert, dxy, dth, self.grid)
            if self.hparams.supervision == "teacher":
                batch = {**batch, "privileged": rigid_shift(batch["privileged"], expert, dxy, dth, self.grid)[0]}
        if self.hparams.supervision == "teacher":
            with torch.no_grad():
                target = self.teacher(batch["privileged"], speed)
        else:
            target = expert
        return image, speed, target

    def _step(self, batch: dict, stage: str, augment: bool) -> torch.Tensor:
        image, speed, target = self._targets_and_inputs(batch, augment)
        pred = self(image, speed)
        loss = (pred - target).abs().mean()
        expert = batch["future_states"][:, :self.hparams.waypoints, :2]
        err = (pred - expert).norm(dim=-1)  # against the expert
        b = image.shape[0]
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=b)
        self.log(f"{stage}/expert_err_m", err.mean(), batch_size=b)
        self.log(f"{stage}/final_err_m", err[:, -1].mean(), batch_size=b)
        if stage != "train":  # per waypoint, and the baseline: straight ahead at the current speed
            straight_err = (self.net.straight_on(speed) - expert).norm(dim=-1)
            self.log(f"{stage}/straight_err_m", straight_err.mean(), batch_size=b)
            for k in range(self.hparams.waypoints):  # waypoint k + 1, (k + 1) * frame_dt_s ahead
                self.log(f"{stage}/err_{k + 1}_m", err[:, k].mean(), batch_size=b)
                self.log(f"{stage}/straight_err_{k + 1}_m", straight_err[:, k].mean(), batch_size=b)
        return loss

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train", augment=True)

    def validation_step(self, batch, batch_idx):
        self._step(batch, "val", augment=False)

    def test_step(self, batch, batch_idx):
        self._step(batch, "test", augment=False)

    def configure_optimizers(self):
        return torch.optim.Adam(self.net.parameters(), lr=self.hparams.lr)

    @classmethod
    def load(cls, path: str, map_location: str = "cpu") -> "LBCModule":
        """A trained LBCModule from its Lightning checkpoint or a shipped name (``lbc_student``,
        ``lbc_teacher``: ``observenet.weights``), in eval mode."""
        from .. import weights

        return weights.load_system(cls, path, "role", "an LBC model", map_location)


__all__ = ["LBCModule", "ROLES", "SUPERVISIONS", "student_image"]
