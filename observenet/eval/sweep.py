"""``SweepSummary``: a Hydra callback that, at the end of a multirun, gathers every run's
closed-loop results into ``<sweep dir>/summary.csv``, ``summary.md`` and the paper's Fig. 10
plots (``observenet.eval.report_sweep.summarise_sweep``). Configured in ``conf/train.yaml`` under
``hydra.callbacks``; a run without results (failed, or closed loop off) is listed as missing."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback


class SweepSummary(Callback):
    def on_multirun_end(self, config, **kwargs: Any) -> None:
        from .report_sweep import summarise_sweep

        sweep_dir = Path(config.hydra.sweep.dir)
        try:
            rows = summarise_sweep(sweep_dir)
        except Exception as exc:  # noqa: BLE001 - the runs' own results stay on disk
            print(f"sweep summary failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            return
        print(f"sweep summary: {len(rows)} rows in {sweep_dir / 'summary.md'}", file=sys.stderr)
