"""LightningDataModule over the generated dataset: generates it when missing, splits 80/10/10
by episode, and serves windows with memory-mapped shards."""

from __future__ import annotations

from pathlib import Path

import lightning as L
from torch.utils.data import ConcatDataset, DataLoader, Subset

from .dataset import frame_stride, horizon_frames, open_splits
from .generate import GenerationSpec, default_out_dir, generate
from .windows import WINDOW, WindowSpec, build_windows


class ObserveNetDataModule(L.LightningDataModule):
    """``data_dir=None`` caches the dataset under ``$OBSERVENET_CACHE/datasets/<hash of the spec>``
    (``generate.cache_root()``: ``~/.cache/observenet`` by default). ``precompute_windows`` computes
    every window once into ``<cache root>/windows/<key>`` (``observenet.data.windows``) and serves
    the windows from there."""

    def __init__(self, *, spec: GenerationSpec, data_dir: str | None = None, tau_i: int = WINDOW.tau_i,
                 horizon_s: float = WINDOW.horizon_s, frame_dt_s: float = WINDOW.frame_dt_s, batch_size: int = 16,
                 num_workers: int = 0, pin_memory: bool = False, split_seed: int = 0,
                 generate_workers: int = 2, test_scenarios: tuple[str, ...] = (),
                 eval_window_stride: int = 1, motion_prior: bool = False,
                 prior_flow: str = WINDOW.prior_flow, with_moving: bool = False, precompute_windows: bool = False,
                 with_privileged: bool = False, extra_data_dirs: tuple[str, ...] = (),
                 drop_before_collision_s: float = 0.0, prior_gap_s: float | None = None):
        super().__init__()
        frame_stride(frame_dt_s)
        horizon_frames(horizon_s, frame_dt_s)
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size} must be >= 1")
        self.spec = spec
        self.data_dir = Path(data_dir) if data_dir else default_out_dir(spec)
        self.tau_i, self.horizon_s, self.frame_dt_s = tau_i, horizon_s, frame_dt_s
        self.batch_size, self.num_workers, self.pin_memory = batch_size, num_workers, pin_memory
        self.split_seed = split_seed
        self.generate_workers = generate_workers
        self.test_scenarios = tuple(test_scenarios)
        if eval_window_stride < 1:
            raise ValueError(f"eval_window_stride={eval_window_stride} must be >= 1")
        self.eval_window_stride = eval_window_stride
        self.motion_prior, self.prior_flow, self.prior_gap_s = motion_prior, prior_flow, prior_gap_s
        self.with_moving = with_moving  # every split carries future_moving (the loss's moving_weight)
        self.precompute_windows = precompute_windows  # read windows from observenet.data.windows's cache
        self.with_privileged = with_privileged  # the privileged view (LBC's teacher): ObserveNet never asks
        # more datasets (LBC's on-policy episodes) joined to the training and validation splits;
        # the test split stays this dataset's, so that runs with and without them compare
        self.extra_data_dirs = tuple(Path(d) for d in extra_data_dirs)
        self.drop_before_collision_s = drop_before_collision_s
        self.splits = None

    def prepare_data(self) -> None:
        if not (self.data_dir / "meta.json").exists():
            generate(self.spec, self.data_dir, workers=self.generate_workers)
        if self.precompute_windows:
            build_windows(self.data_dir, self._window_spec(), self.spec.grid, workers=self.generate_workers)

    def _window_spec(self) -> WindowSpec:
        return WindowSpec(self.tau_i, self.horizon_s, self.frame_dt_s, self.prior_flow, self.prior_gap_s)

    def _open(self, data_dir: Path) -> dict:
        return open_splits(data_dir, grid=self.spec.grid, tau_i=self.tau_i,
                           horizon_s=self.horizon_s, frame_dt_s=self.frame_dt_s,
                           split_seed=self.split_seed, test_scenarios=self.test_scenarios,
                           motion_prior=self.motion_prior, prior_flow=self.prior_flow,
                           with_moving=self.with_moving, with_privileged=self.with_privileged,
                           drop_before_collision_s=self.drop_before_collision_s, prior_gap_s=self.prior_gap_s,
                           windows=(build_windows(data_dir, self._window_spec(), self.spec.grid,
                                                  workers=self.generate_workers)
                                    if self.precompute_windows else None))

    def setup(self, stage: str | None = None) -> None:
        if self.splits is None:
            self.splits = self._open(self.data_dir)
            extra = [self._open(d) for d in self.extra_data_dirs]
            for name in ("train", "val"):
                if extra:
                    self.splits[name] = ConcatDataset([self.splits[name], *(e[name] for e in extra)])

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        data = self.splits[split]
        if split != "train" and self.eval_window_stride > 1:
            data = Subset(data, range(0, len(data), self.eval_window_stride))
        return DataLoader(data, batch_size=self.batch_size, shuffle=shuffle,
                          num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)
