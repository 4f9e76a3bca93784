"""Shipped weights: ``<name>.pt`` (the module's ``state_dict``, float32) and ``<name>.json`` (its
card) in this package's directory; ObserveNet's models, and the baselines' (a card with
``"system": "lbc"`` builds an ``observenet.lbc.LBCModule``, ``"system": "wor"`` an
``observenet.wor.policy.WORPolicyModule``).

Anything that takes a checkpoint path also takes a shipped name::

    ObserveNetModule.load("h5s")                # == observenet.weights.load("h5s")
    python -m observenet.evaluate ckpt=h5s
    python train.py model.init_from=h5s horizon=10s

A string that names an existing file is a path; otherwise, when it looks like a name (no
directory part, no ``.ckpt``/``.pt`` suffix), it is looked up here, and an unknown name fails with
the list of shipped names.

The card (``Card``) holds the module's full hyper-parameters, the digest of the generation spec
of the dataset it was trained on, the training command, epochs, steps, final ``val/loss``,
commit, wall time and CPU, the per-step prediction metrics on the test split (the layout of a
run's ``prediction_metrics.json``) and, once measured, the closed-loop screen.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..model.system import CheckpointMismatch

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_MODEL = "h5s_dagger2"  # what drivers=[observenet] uses without ckpt= (chosen on the screen: README)
CARD_FORMAT = 1
# A shipped model stays small enough to commit: h20s, with its 40 per-frame branches (the paper's
# one branch per future frame), takes 3.1 MiB as float32; the other study points 0.4-1.8 MiB.
MAX_WEIGHTS_BYTES = 4 * 1024 * 1024


class WeightsError(CheckpointMismatch):
    """A shipped model that cannot be used: unknown name, corrupt file, or a card that does not
    match its tensors. The message names the file and what is wrong."""


def shipped() -> list[str]:
    """The names with both a ``.pt`` and a ``.json`` in the weights directory, sorted."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt") if p.with_suffix(".json").is_file())


def looks_like_name(s: str | Path) -> bool:
    """Whether ``s`` is to be read as a shipped name rather than a path: it names no existing
    file, has no directory part and no checkpoint suffix."""
    s = str(s)
    return bool(s) and not Path(s).exists() and "/" not in s and "\\" not in s and not s.endswith((".ckpt", ".pt"))


def paths(name: str) -> tuple[Path, Path]:
    """(``<name>.pt``, ``<name>.json``) of a shipped model; ``WeightsError`` listing the shipped
    names when there is none by that name."""
    pt, card = WEIGHTS_DIR / f"{name}.pt", WEIGHTS_DIR / f"{name}.json"
    if not (pt.is_file() and card.is_file()):
        names = ", ".join(shipped()) or "none"
        raise WeightsError(f"no shipped model named {name!r} in {WEIGHTS_DIR} (shipped: {names}); "
                           f"give a checkpoint path, or export one with `python -m observenet.weights export`")
    return pt, card


@dataclass(frozen=True)
class Card:
    """A shipped model's card (``<name>.json``), as read. ``raw`` is the whole JSON object."""

    name: str
    hparams: dict[str, Any]
    n_parameters: int
    data_digest: str | None
    commit: str | None
    train_wall_s: float | None
    prediction_metrics: dict[str, Any] | None
    raw: dict[str, Any]
    system: str = "observenet"  # which module the weights build: observenet | lbc (observenet.lbc) | wor (observenet.wor)

    @property
    def horizon_s(self) -> float:
        if self.system == "lbc":  # the waypoints' reach
            return float(self.hparams["waypoints"]) * float(self.hparams["frame_dt_s"])
        return float(self.hparams.get("horizon_s", 5.0))

    def metric_at(self, predictor: str, metric: str, t_s: float) -> float:
        """``prediction_metrics[predictor][metric]`` at the step ``t_s`` (nan when absent)."""
        pm = self.prediction_metrics or {}
        steps = pm.get("steps_s", [])
        for i, t in enumerate(steps):
            if abs(t - t_s) < 1e-6:
                try:
                    return float(pm[predictor][metric][i])
                except (KeyError, IndexError, TypeError):
                    return math.nan
        return math.nan


def read_card(name: str) -> Card:
    """The card of a shipped model; ``WeightsError`` naming the file when it is unreadable."""
    _, path = paths(name)
    try:
        raw = json.loads(path.read_text())
        return Card(name=name, hparams=dict(raw["hparams"]), n_parameters=int(raw["n_parameters"]),
                    data_digest=raw.get("data_digest"), commit=raw.get("commit"),
                    train_wall_s=raw.get("train_wall_s"), prediction_metrics=raw.get("prediction_metrics"),
                    raw=raw, system=str(raw.get("system", "observenet")))
    except (ValueError, KeyError, TypeError) as e:
        raise WeightsError(f"card {path} is not a valid ObserveNet card ({type(e).__name__}: {e})") from e


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A ``.pt`` holding a plain ``state_dict``; ``WeightsError`` naming the file when it is not."""
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, or not a torch file
        raise WeightsError(f"weights {path} cannot be read ({type(e).__name__}: {e}); the file is corrupt "
                           f"or truncated: restore it from git (`git checkout -- {path.name}`)") from e
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WeightsError(f"weights {path} hold no state_dict of tensors")
    return sd


def observenet_models() -> list[str]:
    """The shipped ObserveNet models (not another system's, such as LBC's), sorted."""
    return [n for n in shipped() if read_card(n).system == "observenet"]


def load_system(cls, path: str, marker: str, what: str, map_location: str = "cpu"):
    """A baseline's module (``LBCModule``, ``WORPolicyModule``: ``cls``) from a shipped name or a
    Lightning checkpoint whose hyper-parameters hold ``marker``, in eval mode; ValueError naming
    ``path`` when it is another system's (``what`` names this one in the message)."""
    from ..model.system import read_checkpoint

    if looks_like_name(path):
        module = load(str(path), map_location=map_location)
        if not isinstance(module, cls):
            raise ValueError(f"the shipped model {path} is not {what}")
        return module
    ckpt = read_checkpoint(path)  # names the file when it is missing or corrupt
    if marker not in ckpt.get("hyper_parameters", {}):
        raise ValueError(f"{path} is not a checkpoint of {cls.__name__} (no {marker} among its hyper-parameters)")
    return cls.load_from_checkpoint(str(path), map_location=map_location).eval()


def load(name: str, map_location: str = "cpu"):
    """The module of a shipped model (``ObserveNetModule``, or ``LBCModule`` for an LBC card), in
    eval mode, after checking that its card agrees with its tensors (names, shapes, parameter
    count)."""
    from ..model.system import ObserveNetModule

    pt, card_path = paths(name)
    card = read_card(name)
    sd = read_state_dict(pt)
    if card.system == "lbc":
        from ..lbc.system import LBCModule as cls
    elif card.system == "wor":
        from ..wor.policy import WORPolicyModule as cls
    else:
        cls = ObserveNetModule
    try:
        module = cls(**card.hparams)
    except (TypeError, ValueError) as e:
        raise WeightsError(f"card {card_path}: its hparams do not build an {cls.__name__} ({e})") from e
    try:
        module.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()
        raise WeightsError(f"weights {pt} do not match their card {card_path.name} (horizon "
                           f"{card.horizon_s} s): {' '.join(first[:3])}") from e
    if module.n_parameters != card.n_parameters:
        raise WeightsError(f"card {card_path} says {card.n_parameters} parameters, its weights {pt.name} "
                           f"have {module.n_parameters}")
    module.shipped_name = name
    return module.to(map_location).eval()


def source_state_dict(source: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The tensors of a shipped name, a Lightning checkpoint or a plain ``state_dict`` file,
    and a description of where they came from (for ``model.init_from``)."""
    if looks_like_name(source):
        pt, _ = paths(str(source))
        return read_state_dict(pt), f"shipped model {source} ({pt})"
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"model.init_from={str(source)!r}: no such file and no shipped model by that name "
                                f"(shipped: {', '.join(shipped()) or 'none'})")
    if path.suffix == ".pt":  # a plain state_dict, as shipped
        return read_state_dict(path), str(path)
    from ..model.system import read_checkpoint

    return {k: v for k, v in read_checkpoint(path)["state_dict"].items() if isinstance(v, torch.Tensor)}, str(path)


def init_from(module: torch.nn.Module, source: str | Path) -> dict[str, Any]:
    """Copies into ``module`` every tensor of ``source`` whose name and shape match; the rest
    keep their fresh initialisation. Returns ``{"source", "loaded", "fresh", "skipped"}``: the
    names loaded, the module's names left fresh, and the source's names not used."""
    sd, where = source_state_dict(source)
    own = module.state_dict()
    take = {k: v for k, v in sd.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    module.load_state_dict(take, strict=False)
    return {"source": where, "loaded": sorted(take), "fresh": sorted(set(own) - set(take)),
            "skipped": sorted(set(sd) - set(take))}


__all__ = ["CARD_FORMAT", "Card", "DEFAULT_MODEL", "MAX_WEIGHTS_BYTES", "WEIGHTS_DIR", "WeightsError", "init_from",
           "load", "looks_like_name", "observenet_models", "paths", "read_card", "read_state_dict", "shipped",
           "source_state_dict"]
