"""World on Rails' distilled policy: the action values, computed with privileged input, distilled
into a network on the lidar grid alone.

The network sees what ObserveNet and LBC's student see (``observenet.lbc.system.student_image``:
the ``tau_i`` lidar grids warped into the ego frame at t and the route raster, and the ego's
speed) and outputs one logit per discrete action of the backup (``BackupConfig.actions``:
steering command x target speed, target 0 braking). It is trained by the KL divergence from
``softmax(Q / temperature)`` (the ``values`` stage's ``q_ego``) to its softmax, as WOR does.

Shapes: image (B, tau_i + 1, H, W), speed (B,) m/s -> logits (B, A).

Driving (``command``), as WOR drives its policy: the expected steering command and the expected
target speed under the policy's distribution, and a brake (target 0) when the brake actions'
probability exceeds ``brake_probability``.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from ..lbc.network import SPEED_SCALE_MPS, _stage
from ..lbc.system import student_image
from ..perception import GridSpec
from .config import PolicyConfig


class PolicyNet(nn.Module):
    """Stride-2 stages of ``channels`` on the image and a speed plane, flattened, the speed
    joined, ``hidden`` units, ``n_actions`` logits. The grid's side must be a multiple of
    ``2 ** len(channels)``."""

    def __init__(self, in_channels: int, n_actions: int, cells: int, channels: tuple[int, ...] = PolicyConfig.channels,
                 hidden: int = PolicyConfig.hidden):
        super().__init__()
        down = 2 ** len(channels)
        if cells % down:
            raise ValueError(f"a grid of {cells} cells cannot be halved {len(channels)} times (channels={channels})")
        stages, cin = [], in_channels + 1  # + the speed plane
        for c in channels:
            stages.append(_stage(cin, c, 2))
            cin = c
        self.encoder = nn.Sequential(*stages)
        self.head = nn.Sequential(nn.Linear(cin * (cells // down) ** 2 + 1, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, n_actions))

    def forward(self, image: torch.Tensor, speed_mps: torch.Tensor) -> torch.Tensor:
        b, _, h, w = image.shape
        v = (speed_mps / SPEED_SCALE_MPS).reshape(b, 1)
        f = self.encoder(torch.cat([image, v.reshape(b, 1, 1, 1).expand(b, 1, h, w)], 1))
        return self.head(torch.cat([f.flatten(1), v], 1))


def value_targets(q: torch.Tensor, temperature: float) -> torch.Tensor:
    """(B, A) values -> (B, A) the target distribution softmax(Q / temperature)."""
    return torch.softmax(q / temperature, -1)


def distill_loss(logits: torch.Tensor, q: torch.Tensor, temperature: float) -> torch.Tensor:
    """KL(softmax(Q / T) || softmax(logits)), averaged over the batch."""
    return F.kl_div(torch.log_softmax(logits, -1), value_targets(q, temperature), reduction="batchmean")


class WORPolicyModule(L.LightningModule):
    """The distilled policy as a LightningModule. ``actions`` (A, 2) ``[steer_cmd,
    target_speed_mps]`` are the backup's, kept in the hyper-parameters so that a checkpoint says
    what its logits mean; the rest: ``PolicyConfig`` and the windows' grid, history and spacing."""

    def __init__(self, *, actions: list[list[float]], tau_i: int = 5, frame_dt_s: float = 0.5,
                 grid_size_m: float = GridSpec.size_m, grid_resolution_m: float = GridSpec.resolution_m,
                 channels: tuple[int, ...] = PolicyConfig.channels, hidden: int = PolicyConfig.hidden,
                 lr: float = PolicyConfig.lr, temperature: float = PolicyConfig.temperature,
                 brake_probability: float = PolicyConfig.brake_probability):
        super().__init__()
        PolicyConfig(tuple(channels), hidden, lr, temperature, brake_probability)  # the value checks
        acts = np.asarray(actions, np.float64)
        if acts.ndim != 2 or acts.shape[1] != 2 or len(acts) < 1:
            raise ValueError(f"actions must be (A >= 1, 2) [steer_cmd, target_speed_mps], got shape {acts.shape}")
        self.save_hyperparameters()
        self.grid = GridSpec(grid_size_m, grid_resolution_m)
        self.net = PolicyNet(tau_i + 1, len(acts), self.grid.cells, tuple(channels), hidden)
        self.register_buffer("actions", torch.as_tensor(acts, dtype=torch.float32), persistent=False)

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def forward(self, image: torch.Tensor, speed_mps: torch.Tensor) -> torch.Tensor:
        """(B, tau_i + 1, H, W), (B,) -> (B, A) logits."""
        return self.net(image, speed_mps)

    def _step(self, batch: dict, stage: str) -> torch.Tensor:
        logits = self(student_image(batch), batch["past_states"][:, -1, 2])
        q = batch["q"]
        loss = distill_loss(logits, q, self.hparams.temperature)
        b = q.shape[0]
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=b)
        self.log(f"{stage}/best_agree", (logits.argmax(-1) == q.argmax(-1)).float().mean(), batch_size=b)
        # the value the policy's most likely action gives up against the best one
        regret = q.amax(-1) - q.gather(1, logits.argmax(-1, keepdim=True))[:, 0]
        self.log(f"{stage}/regret", regret.mean(), batch_size=b)
        return loss

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train")

    def validation_step(self, batch, batch_idx):
        self._step(batch, "val")

    def configure_optimizers(self):
        return torch.optim.Adam(self.net.parameters(), lr=self.hparams.lr)

    @classmethod
    def load(cls, path: str, map_location: str = "cpu") -> "WORPolicyModule":
        """A trained policy from its Lightning checkpoint or a shipped name (``observenet.weights``), in eval mode."""
        from .. import weights

        return weights.load_system(cls, path, "actions", "a World on Rails policy", map_location)


def command(probs: np.ndarray, actions: np.ndarray, brake_probability: float) -> tuple[float, float, float]:
    """WOR's control from the policy's distribution ``probs`` (A,) over ``actions`` (A, 2):
    (steer_cmd, target_speed_mps, P(brake)); the expected steering command and target speed,
    the target 0 when the brake actions' probability exceeds ``brake_probability``."""
    p = np.asarray(probs, np.float64)
    brake = float(p[actions[:, 1] == 0.0].sum())
    steer = float(p @ actions[:, 0])
    speed = 0.0 if brake > brake_probability else float(p @ actions[:, 1])
    return steer, speed, brake


class PolicyWindows(Dataset):
    """The windows ``items`` of a ``WindowDataset`` with their values: each item is the
    window's ``past_grids``, ``route`` and ``past_states`` and ``q`` (A,) float32.
    ``keys`` (N, 3): the windows' index rows when the values were computed; a window that is not
    the same any more (another dataset, another split) fails here, not in training."""

    def __init__(self, windows, items: np.ndarray, keys: np.ndarray, q: np.ndarray):
        items = np.asarray(items, np.int64)
        if len(items) and (items.max() >= len(windows) or not np.array_equal(windows.index[items], keys)):
            raise ValueError("the values were computed for other windows (another dataset, split or history): "
                             "run the values stage with the policy's data and window settings")
        self.windows, self.items, self.q = windows, items, torch.as_tensor(np.asarray(q, np.float32))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        w = self.windows[int(self.items[i])]
        return {"past_grids": w["past_grids"], "route": w["route"], "past_states": w["past_states"], "q": self.q[i]}


__all__ = ["PolicyNet", "PolicyWindows", "WORPolicyModule", "command", "distill_loss", "value_targets"]
