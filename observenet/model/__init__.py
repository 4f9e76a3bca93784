"""ObserveNet: the pure network (``network``), its Lightning system (``system``), its
hyperparameters (``hparams``, no torch), prediction metrics with baselines (``metrics``) and
figures (``plots``). The names below import on first use, so ``observenet.model.hparams`` stays
free of torch."""

from __future__ import annotations

import importlib

_EXPORTS = {"ObserveNet": "network", "ObserveNetConfig": "network", "count_parameters": "network",
            "CheckpointMismatch": "system", "ObserveNetModule": "system", "read_checkpoint_hparams": "system"}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
