"""ObserveNet: the pure network (``network``), its Lightning system (``system``), prediction
metrics with baselines (``metrics``) and figures (``plots``)."""

from .network import ObserveNet, ObserveNetConfig, count_parameters
from .system import CheckpointMismatch, ObserveNetModule, read_checkpoint_hparams

__all__ = ["CheckpointMismatch", "ObserveNet", "ObserveNetConfig", "ObserveNetModule", "count_parameters",
           "read_checkpoint_hparams"]
