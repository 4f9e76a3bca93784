"""``ClosedLoopEvaluation``: the closed-loop evaluation as a Lightning callback.

At the end of fit (and, with ``every_n_epochs``, after every n-th validation) it drives the
scenarios with the module being trained and logs ``closed_loop/<scenario>/<driver>/<metric>``
(``collisions`` summed over seeds, every other metric its mean over seeds); the report (tables,
plots) goes to ``<out_dir>/final`` or ``<out_dir>/epoch<NNN>``. At the end of fit it drives the
best checkpoint by the monitored metric (the one the test split uses), else the live module.

With ``workers > 1`` the module is saved to ``<out_dir>/closed_loop.ckpt`` so that spawned
episode processes can load it; with one worker it runs in this process on the live module.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback

from .closed_loop import EvalSpec, evaluate

LOGGED = ("collisions", "e_ct_m", "e_phi_rad", "e_a_mps2", "e_delta_rad", "completion_pct", "min_gap_m",
          "min_ttc_s", "nmpc_fallbacks", "tick_ms_median")


def log_keys(results: list[dict[str, Any]]) -> dict[str, float]:
    """``closed_loop/<scenario>/<driver>/<metric>`` from ``report.aggregate`` rows."""
    out: dict[str, float] = {}
    for r in results:
        prefix = f"closed_loop/{r['scenario']}/{r['driver']}"
        for m in LOGGED:
            v = r.get(m) if m == "collisions" else r.get(f"{m}_mean", r.get(m))
            if isinstance(v, (int, float)) and math.isfinite(v):
                out[f"{prefix}/{m}"] = float(v)
    return out


class ClosedLoopEvaluation(Callback):
    def __init__(self, *, scenarios: tuple[str, ...], drivers: tuple[str, ...] = ("dwa", "observenet"),
                 seeds: int = 20, first_seed: int = 0, out_dir: str | Path = "closed_loop",
                 every_n_epochs: int | None = None, workers: int = 1, video: bool = False,
                 max_ticks: int | None = None, progress: bool = True):
        self.spec_kw = dict(scenarios=tuple(scenarios), drivers=tuple(drivers), seeds=seeds,
                            first_seed=first_seed, workers=workers, video=video, max_ticks=max_ticks)
        # bad names and counts fail before training starts
        EvalSpec(out_dir=str(out_dir), **self.spec_kw).check(need_model=False)
        self.out_dir = Path(out_dir)
        self.every_n_epochs = every_n_epochs
        self.progress = progress
        self.results: dict[str, Any] = {}  # tag -> evaluate()'s return value

    def _run(self, trainer, module, tag: str, best: str | None = None) -> None:
        if not trainer.is_global_zero:
            return
        out = self.out_dir / tag
        kw: dict[str, Any] = {"module": module}
        if best:
            kw = {"ckpt": best} if self.spec_kw["workers"] > 1 else {"module": type(module).load(best)}
        elif self.spec_kw["workers"] > 1:
            ckpt = self.out_dir / "closed_loop.ckpt"
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            trainer.save_checkpoint(str(ckpt), weights_only=True)
            kw = {"ckpt": str(ckpt)}
        threads = torch.get_num_threads()
        was_training = module.training
        module.eval()
        try:
            result = evaluate(EvalSpec(out_dir=str(out), **self.spec_kw, **kw), progress=self.progress)
        finally:
            module.train(was_training)
            torch.set_num_threads(threads)  # the drivers run torch on one thread
        self.results[tag] = result
        metrics = log_keys(result["results"])
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=trainer.global_step)
            if hasattr(logger, "save"):
                logger.save()

    def on_validation_epoch_end(self, trainer, module) -> None:
        n = self.every_n_epochs
        if n and not trainer.sanity_checking and (trainer.current_epoch + 1) % n == 0:
            self._run(trainer, module, f"epoch{trainer.current_epoch:03d}")

    def on_fit_end(self, trainer, module) -> None:
        # the best checkpoint by the monitored metric, as the test split uses, else the live module
        cb = trainer.checkpoint_callback
        best = getattr(cb, "best_model_path", "") or None
        self._run(trainer, module, "final", best if best and Path(best).is_file() else None)


__all__ = ["ClosedLoopEvaluation", "log_keys"]
