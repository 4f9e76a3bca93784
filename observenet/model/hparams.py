"""The model's hyperparameters, defined once: ObserveNet's sizes and the system's loss and
optimiser. ``train.py``'s ``model`` schema is this dataclass (``observenet.config``), and
``ObserveNetModule`` and ``ObserveNetConfig`` take their defaults from it. No torch here, so that
the config checks import it cheaply."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional


@dataclass
class ModelConfig:
    """ObserveNet's sizes and the system's loss and optimiser (``ObserveNetModule``)."""

    core: str = "convgru"  # convgru (a ConvGRU over the maps) | gru (a GRU over a flat vector)
    enc_channels: List[int] = field(default_factory=lambda: [24, 48])  # at H/4 and H/8
    hidden_channels: int = 32  # the recurrent state's channels
    branch_channels: int = 16  # per output branch
    motion_prior: bool = True  # branches see the constant-velocity extrapolation of the input
    prior_flow: str = "farneback"  # its dense flow: farneback | farneback_half | dis (docs/model.md)
    # the flow between the newest frame and the lidar frame prior_gap_s before it (0.1-0.4 s), scaled
    # to the frame spacing; null: between the two newest frames, frame_dt_s apart (docs/model.md)
    prior_gap_s: Optional[float] = None
    grid_loss: str = "bce"  # mse (the paper's) | bce | focal
    pos_weight: float = 1.0  # weight of occupied cells in bce / focal
    focal_gamma: float = 2.0
    moving_weight: float = 14.0  # extra grid-loss weight of the moving-object layer's cells at 1 s
    moving_weight_exponent: float = 1.0  # ... times (t_k / 1 s)^exponent at future step t_k
    state_loss_weight: float = 1.0
    lr: float = 5.0e-4  # Adam's peak lr (the paper: 3e-4, constant)
    weight_decay: float = 0.0
    lr_decay_epochs: int = 10  # cosine decay of lr to 0 over the last N of trainer.max_epochs (>= it: all; 0: constant)
    init_from: Optional[str] = None  # a shipped name or checkpoint: its tensors of matching name and shape


DEFAULTS = ModelConfig()

__all__ = ["DEFAULTS", "ModelConfig"]
