"""``ObserveNetModule``: the LightningModule "system" around the pure ``ObserveNet``.

It owns the loss, the optimiser, the validation/test metrics against the copy-last and
constant-velocity baselines, and ``predict(memory, route)`` for the closed loop. It is built
from typed keyword arguments only (no Hydra), so::

    module = ObserveNetModule.load_from_checkpoint("run/checkpoints/last.ckpt")

works in a plain Python session. ``ObserveNetModule.load(path, horizon_s=..., grid=...)`` does
the same and first checks the checkpoint against what the caller expects, naming what differs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.nn import functional as F

from ..data.dataset import frame_stride, horizon_frames, prior_gap_ticks
from ..data.windows import WINDOW
from ..errors import is_int, is_number, need
from ..perception import GridSpec
from .metrics import StepAccumulator, constant_velocity_batch, copy_last, step_key, steps_s
from ..precision import PREDICT_BACKENDS, PREDICT_PRECISIONS
from ..perception.motion import FLOWS
from .hparams import DEFAULTS as D
from .network import ObserveNet, ObserveNetConfig, STATE_SCALE, count_parameters

GRID_LOSSES = ("mse", "bce", "focal")


class CheckpointMismatch(ValueError):
    """A checkpoint that does not fit what the caller asked for (horizon, grid, ...)."""


def check_training_args(*, grid_loss: str, pos_weight: float, focal_gamma: float, moving_weight: float,
                        moving_weight_exponent: float, state_loss_weight: float, lr: float,
                        weight_decay: float, lr_decay_epochs: int) -> None:
    """The ranges of ``ObserveNetModule``'s loss and optimiser arguments: raises ConfigError
    ``<argument>=<value>: <allowed>`` for the first one out of range (train.py prefixes ``model.``)."""
    need(grid_loss in GRID_LOSSES, "grid_loss", grid_loss, f"choose from {', '.join(GRID_LOSSES)}")
    for name, value in (("lr", lr), ("pos_weight", pos_weight), ("state_loss_weight", state_loss_weight)):
        need(is_number(value) and value > 0, name, value, "must be a finite number > 0")
    need(is_number(focal_gamma) and focal_gamma >= 0, "focal_gamma", focal_gamma, "must be a finite number >= 0")
    need(is_number(moving_weight) and moving_weight >= 0, "moving_weight", moving_weight, "must be a finite number >= 0")
    need(is_number(moving_weight_exponent) and 0 <= moving_weight_exponent <= 2, "moving_weight_exponent",
         moving_weight_exponent, "must be in [0, 2]")
    need(is_number(weight_decay) and weight_decay >= 0, "weight_decay", weight_decay, "must be >= 0")
    need(is_int(lr_decay_epochs) and lr_decay_epochs >= 0, "lr_decay_epochs", lr_decay_epochs,
         "must be an integer >= 0 (0: constant lr)")


class ObserveNetModule(L.LightningModule):
    """Self-supervised training of ObserveNet on windows of the recorded dataset.

    Batches are the ``WindowDataset`` dicts: past_grids (B, tau_i, H, W), route (B, H, W),
    past_states (B, tau_i, 4), future_grids (B, K, H, W), future_states (B, K, 4) and
    future_moving (B, K, H, W) in the test split (and in every split with ``moving_weight`` > 0).

    grid_loss: "mse" (the paper's), "bce" (binary cross-entropy with ``pos_weight`` on the
    occupied cells) or "focal" (``focal_gamma``); ``state_loss_weight`` weighs the MSE of
    the scaled future states. ``moving_weight`` > 0 multiplies the grid loss of the cells that
    the dataset's moving-object layer marks at future step ``t_k`` by
    ``1 + moving_weight * (t_k / 1 s) ** moving_weight_exponent`` (the batches then carry
    ``future_moving`` in every split): moving objects are a few cells of 16,384, so without it
    the loss is almost all static scene and the branches learn to drop a car whose future
    position is uncertain (see the README's training section).
    """

    def __init__(self, *, grid_size_m: float = GridSpec.size_m, grid_resolution_m: float = GridSpec.resolution_m,
                 grid_forward_offset_m: float = GridSpec.forward_offset_m, tau_i: int = WINDOW.tau_i,
                 horizon_s: float = WINDOW.horizon_s, frame_dt_s: float = WINDOW.frame_dt_s, core: str = D.core, enc_channels: tuple[int, int] = tuple(D.enc_channels),
                 hidden_channels: int = D.hidden_channels, branch_channels: int = D.branch_channels,
                 next_state_only: bool = False, motion_prior: bool = D.motion_prior, prior_flow: str = D.prior_flow,
                 prior_gap_s: float | None = D.prior_gap_s, grid_loss: str = D.grid_loss, pos_weight: float = D.pos_weight, focal_gamma: float = D.focal_gamma,
                 moving_weight: float = D.moving_weight, moving_weight_exponent: float = D.moving_weight_exponent,
                 state_loss_weight: float = D.state_loss_weight, lr: float = D.lr,
                 weight_decay: float = D.weight_decay, lr_decay_epochs: int = D.lr_decay_epochs,
                 net: torch.nn.Module | None = None):
        super().__init__()
        self.save_hyperparameters(ignore=["net"])
        check_training_args(grid_loss=grid_loss, pos_weight=pos_weight, focal_gamma=focal_gamma,
                            moving_weight=moving_weight, moving_weight_exponent=moving_weight_exponent,
                            state_loss_weight=state_loss_weight, lr=lr, weight_decay=weight_decay,
                            lr_decay_epochs=lr_decay_epochs)
        frame_stride(frame_dt_s)
        if prior_gap_s is not None:
            prior_gap_ticks(prior_gap_s, frame_dt_s)
        self.grid = GridSpec(size_m=grid_size_m, resolution_m=grid_resolution_m,
                             forward_offset_m=grid_forward_offset_m)
        k = 1 if next_state_only else horizon_frames(horizon_s, frame_dt_s)
        self.net_config = ObserveNetConfig(
            grid_cells=self.grid.cells, tau_i=tau_i, horizon_frames=k, core=core,
            enc_channels=tuple(enc_channels), hidden_channels=hidden_channels,
            branch_channels=branch_channels, next_state_only=next_state_only, motion_prior=motion_prior,
            prior_flow=prior_flow, prior_gap_s=prior_gap_s)
        self.net = net if net is not None else ObserveNet(self.net_config)
        self.k = k
        self.steps_s = steps_s(k, frame_dt_s)
        # moving_weight * (t_k / 1 s)^exponent for future step k: a car's future position spreads
        # with t, so the probability per cell it leaves falls and a fixed weight loses it at long t
        self.register_buffer("moving_weight_per_step",
                             moving_weight * torch.tensor(self.steps_s) ** moving_weight_exponent, persistent=False)
        self.register_buffer("state_scale", torch.tensor(STATE_SCALE), persistent=False)
        self.run_dir: Path | None = None  # where test metrics and plots go (train() sets it)
        self._acc: dict[str, StepAccumulator] = {}
        self._example: dict | None = None
        self._onnx: tuple | None = None  # (parameter versions, OnnxForward) of predict's onnxruntime backend

    # -- the network -----------------------------------------------------------------------
    def forward(self, past_grids, route, past_states, motion_prior=None):
        return self.net(past_grids, route, past_states, motion_prior)

    @property
    def uses_moving_layer(self) -> bool:
        """Whether training batches must carry ``future_moving`` (the moving-object weight)."""
        return self.hparams.moving_weight > 0 and not self.net_config.next_state_only

    @property
    def n_parameters(self) -> int:
        return count_parameters(self.net)

    # -- losses ----------------------------------------------------------------------------
    def grid_loss(self, logits: torch.Tensor, target: torch.Tensor,
                  moving: torch.Tensor | None = None) -> torch.Tensor:
        """logits, target, moving: (B, K, H, W); ``moving`` (in {0, 1}) is used with ``moving_weight``."""
        hp = self.hparams
        weight = None
        if hp.moving_weight > 0:
            if moving is None:
                raise ValueError("moving_weight > 0 needs the batches' future_moving (the DataModule's "
                                 "with_moving=True)")
            weight = 1 + self.moving_weight_per_step.view(1, -1, 1, 1) * moving
        if hp.grid_loss == "mse":
            sq = (torch.sigmoid(logits) - target) ** 2
            # a mean over cells, as BCE's ``weight`` gives (F.mse_loss's ``weight`` divides by its sum)
            return sq.mean() if weight is None else (weight * sq).mean()
        if hp.grid_loss == "bce":
            return F.binary_cross_entropy_with_logits(
                logits, target, weight=weight, pos_weight=logits.new_tensor(hp.pos_weight))
        # focal: BCE scaled by (1 - p_t)^gamma, positives weighted by pos_weight as in "bce"
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        p = torch.sigmoid(logits)
        p_t = p * target + (1 - p) * (1 - target)
        w = target * hp.pos_weight + (1 - target)
        if weight is not None:
            w = w * weight
        return (w * (1 - p_t) ** hp.focal_gamma * bce).mean()

    def losses(self, batch) -> dict[str, torch.Tensor]:
        logits, states = self(batch["past_grids"], batch["route"], batch["past_states"], batch.get("motion_prior"))
        target_states = batch["future_states"][:, :self.k]
        err = (states - target_states) / self.state_scale
        err = torch.cat([err[..., :3], torch.atan2(torch.sin(err[..., 3:]), torch.cos(err[..., 3:]))], -1)
        out = {"state": (err ** 2).mean()}
        total = self.hparams.state_loss_weight * out["state"]
        if logits is not None:
            out["grid"] = self.grid_loss(logits, batch["future_grids"], batch.get("future_moving"))
            total = total + out["grid"]
        out["loss"] = total
        out["_logits"], out["_states"] = logits, states
        return out

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        loss = out["loss"]
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite training loss ({loss.item()}) at epoch {self.current_epoch}, step "
                f"{self.global_step}: training stopped; the checkpoints saved so far are untouched "
                f"(resume from the last good one with ckpt_path=last, perhaps with a lower model.lr="
                f"{self.hparams.lr})")
        bs = batch["past_grids"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        for name in ("grid", "state"):
            if name in out:
                self.log(f"train/{name}_loss", out[name], batch_size=bs)
        return loss

    def validation_step(self, batch, batch_idx):
        out = self.losses(batch)
        bs = batch["past_grids"].shape[0]
        self.log("val/loss", out["loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        for name in ("grid", "state"):
            if name in out:
                self.log(f"val/{name}_loss", out[name], batch_size=bs, sync_dist=True)
        if out["_logits"] is not None:
            acc = self._acc.setdefault("val", StepAccumulator(self.k))
            moving = batch.get("future_moving", torch.zeros_like(batch["future_grids"]))
            acc.update(torch.sigmoid(out["_logits"]), batch["future_grids"], moving)

    def _sum_over_processes(self, t: torch.Tensor) -> torch.Tensor:
        """Under DDP each process saw its share of the windows: the sum of ``t`` over all of
        them (on the CPU, in ``t``'s dtype), so every process computes the whole split's metrics."""
        trainer = self._trainer
        if trainer is None or trainer.world_size == 1:
            return t
        return trainer.strategy.reduce(t.to(self.device), reduce_op="sum").to("cpu", t.dtype)

    def _sum_accumulator(self, acc: StepAccumulator) -> None:
        for name, t in acc.sums.items():
            acc.sums[name] = self._sum_over_processes(t)

    def on_validation_epoch_end(self) -> None:
        acc = self._acc.pop("val", None)
        if acc is None:
            return
        self._sum_accumulator(acc)
        m = acc.compute()
        for name in ("mse", "iou"):
            for t, v in zip(self.steps_s, m[name]):
                if t in (1.0, self.steps_s[-1]) and math.isfinite(v):
                    self.log(f"val/{name}@{step_key(t)}", v, sync_dist=True)

    # -- test: the model against copy-last and constant velocity on the same windows -------------
    def on_test_epoch_start(self) -> None:
        self._acc = {name: StepAccumulator(self.k) for name in ("model", "copy_last", "const_vel")}
        self._state_err = torch.zeros(self.k, 2, dtype=torch.float64)  # sum of position error, count
        self._example = None

    def test_step(self, batch, batch_idx):
        out = self.losses(batch)
        bs = batch["past_grids"].shape[0]
        self.log("test/loss", out["loss"], batch_size=bs, sync_dist=True)
        pos_err = (out["_states"][..., :2] - batch["future_states"][:, :self.k, :2]).norm(dim=-1)
        self._state_err[:, 0] += pos_err.sum(0).double().cpu()
        self._state_err[:, 1] += bs
        if out["_logits"] is None:
            return
        target, moving, past = batch["future_grids"], batch["future_moving"], batch["past_grids"]
        prob = torch.sigmoid(out["_logits"])
        self._acc["model"].update(prob, target, moving)
        self._acc["copy_last"].update(copy_last(past, self.k), target, moving)
        # the baseline is full-resolution Farneback between the two newest frames, whatever flow
        # and gap the network's prior uses
        same = ("motion_prior" in batch and self.net_config.prior_flow == "farneback"
                and self.net_config.prior_gap_s is None)
        const_vel = batch["motion_prior"] if same else constant_velocity_batch(past, self.k, "farneback")
        self._acc["const_vel"].update(const_vel, target, moving)
        if self._example is None:
            moving_sum = moving.flatten(1).sum(1)
            i = int(moving_sum.argmax())  # the window with the most moving cells: shows motion
            self._example = {k: v[i].detach().cpu() for k, v in batch.items()}
            self._example["prob"] = prob[i].detach().float().cpu()  # float32 for the plots under bf16-mixed
            self._example["pred_states"] = out["_states"][i].detach().float().cpu()

    def on_test_epoch_end(self) -> None:
        self.prediction_metrics = result = {"steps_s": self.steps_s}
        self._state_err = self._sum_over_processes(self._state_err)
        for acc in self._acc.values():
            self._sum_accumulator(acc)
        err = self._state_err
        result["model_state_pos_err_m"] = (err[:, 0] / err[:, 1].clamp(min=1)).tolist()
        if self.net_config.next_state_only:
            self._write(result)
            return
        for name, acc in self._acc.items():
            result[name] = acc.compute()
        for name in ("model", "copy_last", "const_vel"):
            for metric, values in result[name].items():
                for t, v in zip(self.steps_s, values):
                    if math.isfinite(v):  # equal on every process (summed above): sync_dist only quiets DDP
                        self.log(f"test/{metric}@{step_key(t)}" if name == "model"
                                 else f"test/{name}/{metric}@{step_key(t)}", v, sync_dist=True)
        self._write(result)

    def _write(self, result: dict) -> None:
        if self.run_dir is None or self.global_rank != 0:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "prediction_metrics.json").write_text(json.dumps(result, indent=1))
        if "model" in result:
            from .plots import plot_horizon_curves, plot_prediction
            figs = {"metrics_vs_horizon": plot_horizon_curves(result)}
            if self._example is not None:
                figs["prediction_examples"] = plot_prediction(self._example, self.grid, self.steps_s)
            for name, fig in figs.items():
                fig.savefig(self.run_dir / f"{name}.png", dpi=110)
                experiment = getattr(self.logger, "experiment", None)
                if hasattr(experiment, "add_figure"):
                    experiment.add_figure(f"test/{name}", fig)
            import matplotlib.pyplot as plt
            for fig in figs.values():
                plt.close(fig)

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        decay_epochs = self.hparams.get("lr_decay_epochs", 0)  # absent from older checkpoints: constant lr
        if not decay_epochs:
            return optimizer
        max_epochs = self.trainer.max_epochs
        by_steps = (max_epochs is None or max_epochs < 1) and (self.trainer.max_steps or -1) > 0
        if not by_steps and (max_epochs is None or max_epochs < 1):
            raise ValueError(f"lr_decay_epochs={decay_epochs} needs a finite trainer.max_epochs or max_steps "
                             f"(got max_epochs={max_epochs})")
        total_steps = max(float(self.trainer.estimated_stepping_batches), 1.0)
        # fraction of training at which the decay starts: a run bounded by max_steps decays over all of it
        start = 0.0 if by_steps else max(0.0, 1.0 - decay_epochs / max_epochs)
        trainer = self.trainer

        def factor(_) -> float:
            # a function of the trainer's global step, not of the scheduler's own counter, so that a
            # resume from a checkpoint saved without this scheduler lands on the right lr too
            progress = min(trainer.global_step / total_steps, 1.0)
            if progress <= start:
                return 1.0
            return 0.5 * (1.0 + math.cos(math.pi * (progress - start) / (1.0 - start)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    # -- the closed loop -------------------------------------------------------------------
    @torch.inference_mode()  # no autograd bookkeeping at all: ~1 ms of the ~11 ms forward
    def predict(self, memory, route_xy_world, *, precision: str = "32", prior_flow: str | None = None,
                prior_gap_s: float | None = None, backend: str = "torch") -> tuple[np.ndarray | None, np.ndarray]:
        """One prediction from an ``AugmentedMemory`` holding ``tau_i`` frames.

        route_xy_world: (N, 2) world-frame reference route (or a ``Route``).
        precision: "32", or "bf16": the forward under a bfloat16 autocast (the state head stays
        float32); the README's model benchmark compares both on the test split.
        prior_flow: the motion prior's flow (``motion.FLOWS``) in place of the one the model was
        trained with (None: that one); the prior is an input, not a weight, and the README's
        training section measures what a swap costs ("dis" for a Farneback-trained model: nothing).
        prior_gap_s: the prior's flow over this gap (``model.prior_gap_s``) in place of the model's
        (None: the model's).
        backend: "torch" (the eager forward), or "onnxruntime": the same forward exported to ONNX
        (``model.export``) and run by ONNX Runtime on ``torch.get_num_threads()`` threads, float32
        only, about half the time for one window on one thread; the export (about 10 s) is kept
        until the parameters change.
        Returns (grids (K, H, W) float32 occupancy probabilities, or None with
        ``next_state_only``; states (K, 4) float32 ``[x, y, v, phi]``), both in the ego frame
        of the newest frame in memory, for t + frame_dt_s .. t + K frame_dt_s.
        """
        if precision not in PREDICT_PRECISIONS:
            raise ValueError(f"predict precision={precision!r}; choose from {', '.join(PREDICT_PRECISIONS)}")
        if backend not in PREDICT_BACKENDS:
            raise ValueError(f"predict backend={backend!r}; choose from {', '.join(PREDICT_BACKENDS)}")
        if backend == "onnxruntime" and (precision != "32" or self.device.type != "cpu"):
            raise ValueError(f"predict backend='onnxruntime' runs float32 on the CPU; got precision={precision!r} "
                             f"on {self.device.type} (use backend='torch')")
        if prior_flow is not None and prior_flow not in FLOWS:
            raise ValueError(f"predict prior_flow={prior_flow!r}; choose from {', '.join(FLOWS)}")
        if not memory.ready:
            raise ValueError(f"the memory holds {len(memory)} frames; ObserveNet needs tau_i="
                             f"{self.hparams.tau_i} (push more ticks first)")
        if abs(memory.frame_dt_s - self.hparams.frame_dt_s) > 1e-9:
            raise ValueError(f"memory.frame_dt_s={memory.frame_dt_s} but the model was trained with "
                             f"frame_dt_s={self.hparams.frame_dt_s}")
        from ..memory import motion_prior, network_inputs

        grids, states, route = network_inputs(memory, route_xy_world, self.grid)
        prior = None
        if self.net_config.motion_prior and not self.net_config.next_state_only:
            prior = motion_prior(memory, grids, self.k, prior_flow or self.net_config.prior_flow,
                                 prior_gap_s or self.net_config.prior_gap_s, self.grid).astype(np.float32)[None]
        if backend == "onnxruntime":
            logits, pred = self.onnx_forward()(grids[None], route[None], states[None], prior)
            prob = None if logits is None else torch.from_numpy(logits[0]).sigmoid_().numpy()  # ours to overwrite
            return prob, pred[0]
        was_training = self.training
        if was_training:  # eval() walks every submodule: ~0.2 ms, so only when needed
            self.eval()
        dev = self.device
        if prior is not None:
            prior = torch.from_numpy(prior).to(dev)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            logits, pred = self(torch.from_numpy(grids)[None].to(dev), torch.from_numpy(route)[None].to(dev),
                                torch.from_numpy(states)[None].to(dev), prior)
        if was_training:
            self.train()
        prob = None if logits is None else logits[0].float().sigmoid_().cpu().numpy()  # logits: ours to overwrite
        return prob, pred[0].cpu().numpy()

    def __getstate__(self) -> dict:
        # an InferenceSession cannot be pickled or deep-copied (DDP spawn, copy.deepcopy): the
        # copy exports its own when its predict first asks for one
        state = super().__getstate__()
        state["_onnx"] = None
        return state

    def onnx_forward(self):
        """``predict``'s onnxruntime forward (``model.export.OnnxForward``) of the current weights:
        exported again (about 10 s) only when a parameter has changed since, e.g. by an optimizer
        step or ``load_state_dict`` (both bump the tensors' version counters)."""
        from .export import OnnxForward

        key = (id(self.net),) + tuple(p._version for p in self.net.parameters())
        if self._onnx is None or self._onnx[0] != key:
            self._onnx = (key, OnnxForward(self.net, threads=torch.get_num_threads()))
        return self._onnx[1]

    # -- loading with checks ------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, *, horizon_s: float | None = None, grid: GridSpec | None = None,
             tau_i: int | None = None, frame_dt_s: float | None = None,
             map_location: str = "cpu") -> "ObserveNetModule":
        """``load_from_checkpoint`` after checking the checkpoint's horizon, grid, history and
        frame spacing against the caller's (None: not checked); errors name the file and the fix.
        ``path`` may also be a shipped model's name (``observenet.weights``), e.g. ``"h5s"``."""
        from .. import weights

        shipped = weights.looks_like_name(path)
        hp = weights.read_card(str(path)).hparams if shipped else read_checkpoint_hparams(path)
        expected = {"horizon_s": horizon_s, "tau_i": tau_i, "frame_dt_s": frame_dt_s}
        if grid is not None:
            expected.update(grid_size_m=grid.size_m, grid_resolution_m=grid.resolution_m,
                            grid_forward_offset_m=grid.forward_offset_m)
        wrong = [f"{k}={hp.get(k)!r} (expected {v!r})" for k, v in expected.items()
                 if v is not None and hp.get(k) is not None and not _same(hp.get(k), v)]
        if wrong:
            raise CheckpointMismatch(f"checkpoint {path} was trained with {', '.join(wrong)}; train one "
                                     f"for this setting or pass a matching checkpoint")
        if shipped:
            return weights.load(str(path), map_location=map_location)
        return cls.load_from_checkpoint(str(path), map_location=map_location)


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(float(a) - float(b)) <= 1e-9 * max(1.0, abs(float(b)))
    return a == b


def read_checkpoint_hparams(path: str | Path) -> dict:
    """The hyper-parameters stored in a Lightning checkpoint, or in a shipped model's card when
    ``path`` is a shipped name; a clear error if it is neither."""
    from .. import weights

    if weights.looks_like_name(path):
        return dict(weights.read_card(str(path)).hparams)
    return dict(read_checkpoint(path).get("hyper_parameters", {}))


def read_checkpoint(path: str | Path) -> dict:
    """A Lightning checkpoint of ``ObserveNetModule`` as torch loads it; ``FileNotFoundError`` or
    ``CheckpointMismatch`` naming the file when it is missing, corrupt or no such checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist (train one with `python train.py`, "
                                f"or point ckpt= at <run dir>/checkpoints/last.ckpt)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated or not a torch file at all
        raise CheckpointMismatch(f"checkpoint {path} cannot be read ({type(e).__name__}: {e}); it is corrupt "
                                 f"or truncated: use another checkpoint of the run (e.g. the epoch ones "
                                 f"in the same directory) or train again") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointMismatch(f"{path} is not a Lightning checkpoint of ObserveNetModule (no state_dict)")
    return ckpt


__all__ = ["CheckpointMismatch", "GRID_LOSSES", "ObserveNetModule", "read_checkpoint_hparams"]
