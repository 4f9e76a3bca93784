"""Structured-config schemas of observenet's command lines, registered in Hydra's ConfigStore
so a wrong type fails at start-up naming the key; value checks happen in the typed objects the
configs are turned into (``GridSpec``, ``PerceptionConfig``, ``GenerationSpec``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

from sim_pybullet.config import ScenarioConfig
from sim_pybullet.scenarios import SCENARIOS


@dataclass
class GenerateConfig:
    """``python -m observenet.data.generate``."""

    scenarios: List[str] = field(default_factory=lambda: list(SCENARIOS))
    n_samples: int = 90_000  # lidar + state pairs, one per 10 Hz tick
    samples_per_shard: int = 3_000
    seed: int = 0
    out_dir: Optional[str] = None  # null: outputs/datasets/<digest of the generation spec>
    workers: int = 2  # local process pool
    shard_index: int = 0  # this job's share of the shards: k % num_shards == shard_index
    num_shards: int = 1
    lidar_noise_std_m: float = 0.02
    lidar_culling: bool = True  # cast only the rays that can pass the perception filters (same grids)
    grid: Dict[str, Any] = field(default_factory=dict)  # GridSpec fields (size_m, resolution_m, ...)
    perception: Dict[str, Any] = field(default_factory=dict)  # PerceptionConfig fields


# -- training: python train.py -----------------------------------------------------------------

@dataclass
class GridConfig:
    size_m: float = 102.4  # side of the square ego-centred grid
    resolution_m: float = 0.8  # cell side -> 128 x 128 cells
    forward_offset_m: float = 0.0  # grid centre ahead of the rear axle


@dataclass
class DataConfig:
    """The dataset (generated and cached when ``data_dir`` has none) and its loaders."""

    data_dir: Optional[str] = None  # null: outputs/datasets/<digest of the generation spec>
    scenarios: List[str] = field(default_factory=lambda: list(SCENARIOS))
    n_samples: int = 90_000  # lidar + state pairs at the 10 Hz tick
    samples_per_shard: int = 3_000
    seed: int = 0  # generation seed
    lidar_noise_std_m: float = 0.02
    generate_workers: int = 2
    grid: GridConfig = field(default_factory=GridConfig)
    perception: Dict[str, Any] = field(default_factory=dict)  # PerceptionConfig fields
    batch_size: int = 32
    num_workers: int = 2  # DataLoader worker processes
    pin_memory: bool = False
    split_seed: int = 0  # the 80/10/10 split by episode
    eval_window_stride: int = 1  # validate / test on every n-th window (neighbours are 0.1 s apart)


@dataclass
class ModelConfig:
    """ObserveNet's sizes and the system's loss and optimiser (``ObserveNetModule``)."""

    core: str = "convgru"  # convgru | gru
    enc_channels: List[int] = field(default_factory=lambda: [24, 48])
    hidden_channels: int = 32
    branch_channels: int = 16
    motion_prior: bool = True  # branches see the constant-velocity extrapolation of the input
    grid_loss: str = "bce"  # mse (the paper's) | bce | focal
    pos_weight: float = 3.0  # weight of occupied cells in bce / focal
    focal_gamma: float = 2.0
    state_loss_weight: float = 1.0
    lr: float = 3.0e-4  # Adam, as in the paper
    weight_decay: float = 0.0


@dataclass
class TrainerConfig:
    """Lightning ``Trainer`` arguments (a subset; ``extra`` passes any other)."""

    max_epochs: int = 6  # the paper trained 10,000 epochs; a config value, not our default
    accelerator: str = "cpu"
    devices: Any = 1
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str = "32-true"
    limit_train_batches: Any = 0.4  # fraction or count of batches per epoch (random subset: shuffled)
    limit_val_batches: Any = 0.25
    limit_test_batches: Any = 1.0
    val_check_interval: Any = 1.0
    log_every_n_steps: int = 20
    gradient_clip_val: Optional[float] = 1.0
    fast_dev_run: Any = False
    deterministic: bool = False
    num_threads: Optional[int] = None  # torch intra-op threads; null: torch's default
    extra: Dict[str, Any] = field(default_factory=dict)


@dataclass
class CheckpointConfig:
    monitor: str = "val/loss"
    save_top_k: int = 1
    every_n_train_steps: Optional[int] = 500  # also mid-epoch, so a killed run loses little
    save_last: bool = True


@dataclass
class CallbacksConfig:
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    progress_bar: bool = True


@dataclass
class LoggerConfig:
    name: str = "csv"  # csv | tensorboard


@dataclass
class AblationConfig:
    """The paper's ablations: Kalman filter off, or control on the predicted next state only."""

    name: str = "none"  # none | no_kalman | next_state_only
    kalman: bool = True
    next_state_only: bool = False


# -- closed loop: python -m observenet.evaluate, and the training callback ------------------------

@dataclass
class EvaluateConfig:
    """``python -m observenet.evaluate``: drivers x scenarios x seeds in closed loop."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)  # conf/scenario/<name>.yaml
    drivers: List[str] = field(default_factory=lambda: ["dwa", "observenet"])
    ckpt: Optional[str] = None  # needed only by the learned drivers (observenet, no_kalman, next_state_only)
    seeds: int = 20  # per scenario: first_seed, first_seed + 1, ...
    first_seed: int = 0
    out_dir: Optional[str] = None  # null: Hydra's run dir
    workers: int = 1  # episodes in parallel processes
    video: bool = False  # an MP4 per episode
    max_ticks: Optional[int] = None  # cut episodes short (smoke tests)
    lidar_noise_std_m: float = 0.02
    oracle_horizon_s: Optional[float] = None  # null: the checkpoint's horizon, else 5 s
    real_time: bool = False  # true: NMPC solves also bounded by wall/CPU time (results then depend on load)


@dataclass
class ClosedLoopConfig:
    """The ``ClosedLoopEvaluation`` callback of ``train.py``: at the end of fit (and every
    ``every_n_epochs``), drive ``scenarios`` (``[]``: ``eval_scenarios``, or all six if that is
    empty too) with ``drivers``; ``observenet`` stands for the run's ablation driver."""

    enabled: bool = False
    scenarios: List[str] = field(default_factory=list)
    drivers: List[str] = field(default_factory=lambda: ["dwa", "observenet"])
    seeds: int = 20
    first_seed: int = 0
    every_n_epochs: Optional[int] = None  # null: only at the end of fit
    workers: int = 1
    video: bool = False
    max_ticks: Optional[int] = None


@dataclass
class TrainConfig:
    """``python train.py``: generate/reuse the dataset, train ObserveNet, test its predictions."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    horizon_s: float = 5.0  # prediction horizon (the horizon group: 1s 2s 5s 10s 20s)
    frame_dt_s: float = 0.5  # predictor frame spacing, a multiple of the 0.1 s tick
    tau_i: int = 5  # past frames in the Augmented Memory
    seed: int = 0
    ckpt_path: Optional[str] = None  # "last": resume from <run_dir>/checkpoints/last.ckpt
    run_test: bool = True  # prediction metrics on the test split after fit
    eval_scenarios: List[str] = field(default_factory=list)  # [] all; else the test windows of these
    run_dir: Optional[str] = None  # null: Hydra's output directory
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)


def register_configs() -> None:
    """Idempotent; runs on import so that ``@hydra.main`` entry points find the schemas."""
    cs = ConfigStore.instance()
    cs.store(name="generate_schema", node=GenerateConfig)
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)


register_configs()
