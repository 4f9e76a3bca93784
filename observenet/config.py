"""Structured-config schemas of observenet's command lines, registered in Hydra's ConfigStore
so a wrong type fails at start-up naming the key; value checks happen in the typed objects the
configs are turned into (``GridSpec``, ``PerceptionConfig``, ``GenerationSpec``) and, for what
the schema cannot say (unknown ``+key`` overrides, the grid, the Lightning ``Trainer`` arguments, the
checkpoint monitor), in the ``check_*`` functions at the end, which raise ``ConfigError`` with
``<dotted key>=<value>: <what is allowed>``."""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

from hydra.core.config_store import ConfigStore


from sim_pybullet.config import ScenarioConfig
from sim_pybullet.scenarios import SCENARIOS

from .errors import ConfigError, fail, is_int, is_number
from .data.windows import WINDOW  # the window's defaults
from .model.hparams import ModelConfig  # the model schema, defined beside the model
from .perception.grid import GridSpec
from .wor.config import VALUES_BACKUP as _WORBackup, EgoFitConfig as _WOREgoFit  # the WOR defaults
from .wor.config import PolicyConfig as _WORPolicy, TransitionSpec as _WORTransitions, ValuesConfig as _WORValues


@dataclass
class DatasetConfig:
    """The generation spec's fields that both command lines share (``GenerationSpec``)."""

    scenarios: List[str] = field(default_factory=lambda: list(SCENARIOS))
    n_samples: int = 90_000  # lidar + state pairs, one per 10 Hz tick
    samples_per_shard: int = 3_000
    seed: int = 0  # generation seed
    lidar_noise_std_m: float = 0.02
    perception: Dict[str, Any] = field(default_factory=dict)  # PerceptionConfig fields


@dataclass
class GenerateConfig(DatasetConfig):
    """``python -m observenet.data.generate``."""

    out_dir: Optional[str] = None  # null: $OBSERVENET_CACHE/datasets/<digest of the generation spec>
    workers: int = 2  # local process pool
    shard_index: int = 0  # this job's share of the shards: k % num_shards == shard_index
    num_shards: int = 1
    lidar_culling: bool = True  # cast only the rays that can pass the perception filters (same grids)
    grid: Dict[str, Any] = field(default_factory=dict)  # GridSpec fields (size_m, resolution_m, ...)
    driver: str = "expert"  # or a closed-loop driver of observenet.registry: on-policy data
    ckpt: Optional[str] = None  # the trained model of a learned driver (a shipped name or a path)


# -- training: python train.py -----------------------------------------------------------------

@dataclass
class GridConfig:
    """``GridSpec``'s fields, with its defaults."""

    size_m: float = GridSpec.size_m  # side of the square ego-centred grid
    resolution_m: float = GridSpec.resolution_m  # cell side
    forward_offset_m: float = GridSpec.forward_offset_m  # grid centre ahead of the rear axle


@dataclass
class DataConfig(DatasetConfig):
    """The dataset (generated and cached when ``data_dir`` has none) and its loaders."""

    data_dir: Optional[str] = None  # null: $OBSERVENET_CACHE/datasets/<digest of the generation spec>
    generate_workers: int = 2
    grid: GridConfig = field(default_factory=GridConfig)
    batch_size: int = 32
    num_workers: int = 2  # DataLoader worker processes
    pin_memory: bool = False
    split_seed: int = 0  # the 80/10/10 split by episode
    eval_window_stride: int = 1  # validate / test on every n-th window (neighbours are 0.1 s apart)
    precompute_windows: bool = True  # every window computed once into $OBSERVENET_CACHE/windows (observenet.data.windows)
    # on-policy data (DAgger): datasets a closed-loop driver drove (generate driver=<name> ...),
    # joined to the training and validation splits; the test split stays data_dir's, so that runs
    # with and without them compare. A collided episode's last seconds are dropped.
    on_policy_data: List[str] = field(default_factory=list)
    drop_before_collision_s: float = 1.0


@dataclass
class TrainerConfig:
    """Lightning ``Trainer`` arguments (a subset; ``extra`` passes any other)."""

    max_epochs: int = 9  # of 40 % of the training windows each (limit_train_batches); the paper trained 10,000
    accelerator: str = "cpu"
    devices: Any = 1
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str = "auto"  # auto: bf16-mixed on CPUs with native bfloat16, else 32-true; or a Lightning value
    limit_train_batches: Any = 0.4  # fraction or count of batches per epoch (random subset: shuffled)
    limit_val_batches: Any = 0.25
    limit_test_batches: Any = 1.0
    val_check_interval: Any = 1.0
    log_every_n_steps: int = 20
    gradient_clip_val: Optional[float] = 1.0
    fast_dev_run: Any = False
    deterministic: Any = False  # true, false or "warn" (Lightning's values; checked in check_train_config)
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
    drivers: List[str] = field(default_factory=lambda: ["dwa", "observenet"])  # names of observenet.registry
    ckpt: Optional[str] = None  # a checkpoint or a shipped name; null: the default shipped model
    seeds: int = 20  # per scenario: first_seed, first_seed + 1, ...
    first_seed: int = 0
    # scenario=town (suite=town): episodes per route, each repeat k = first_seed ... its own
    # traffic seed (takes the place of seeds); null: seeds
    repeats: Optional[int] = None
    routes: Optional[List[str]] = None  # scenario=town: these routes of conf/town/routes.yaml (r00 ...); null: all
    out_dir: Optional[str] = None  # null: Hydra's run dir
    workers: int = 1  # episodes in parallel processes
    video: bool = False  # an MP4 per episode
    max_ticks: Optional[int] = None  # cut episodes short (smoke tests)
    lidar_noise_std_m: float = 0.02
    oracle_horizon_s: Optional[float] = None  # the oracles' and const_vel's; null: the checkpoint's horizon, else 5 s
    real_time: bool = False  # true: NMPC solves also bounded by wall/CPU time (results then depend on load)
    predict_precision: str = "32"  # "bf16": the forward under a bfloat16 autocast (CPUs with native bf16)
    predict_prior_flow: Optional[str] = None  # null: the checkpoint's motion-prior flow; dis: ~3 ms faster (docs/model.md)
    predict_prior_gap_s: Optional[float] = None  # null: the checkpoint's prior gap (const_vel: its model's); 0.1-0.4 s (docs/model.md)
    predict_backend: str = "torch"  # onnxruntime: the forward by ONNX Runtime, about half its time (float32; docs/model.md)
    temporal: Dict[str, Any] = field(default_factory=dict)  # TemporalConfig overrides (checked by EvalSpec)
    nmpc: Dict[str, Any] = field(default_factory=dict)  # NMPCConfig overrides for every driver (checked by EvalSpec)
    ckpt_lbc: Optional[str] = None  # LBC's student checkpoint (drivers lbc, lbc_pid); null: the shipped lbc_student
    ckpt_lbc_teacher: Optional[str] = None  # LBC's teacher checkpoint (lbc_teacher); null: the shipped lbc_teacher
    ckpt_wor: Optional[str] = None  # World on Rails' policy checkpoint (wor); null: the shipped wor
    wor_ego_params: Optional[str] = None  # wor_values' fitted ego_params.json (python -m observenet.wor.train); null: nominal eq. 2
    # ablation: the paper's ablation study from the shipped models, one out_dir/<model>/ per point
    # and out_dir/summary.md with Fig. 10; the study picks its own drivers and models
    study: Optional[str] = None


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
    horizon_s: float = WINDOW.horizon_s  # prediction horizon (the horizon group: 1s 2s 5s 10s 20s)
    frame_dt_s: float = WINDOW.frame_dt_s  # predictor frame spacing, a multiple of the 0.1 s tick
    tau_i: int = WINDOW.tau_i  # past frames in the Augmented Memory
    seed: int = 0
    ckpt_path: Optional[str] = None  # "last": resume from <run_dir>/checkpoints/last.ckpt
    run_test: bool = True  # prediction metrics on the test split after fit
    eval_scenarios: List[str] = field(default_factory=list)  # [] all; else the test windows of these
    run_dir: Optional[str] = None  # null: Hydra's output directory
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    train: bool = True  # false: no training; the closed loop of `weights` (the ablation study's evaluation-only form)
    weights: Optional[str] = None  # train=false: the shipped name or checkpoint to drive (conf/study_point/<point>.yaml sets it)


# -- Learning by Cheating: python -m observenet.lbc.train -------------------------------------------

@dataclass
class LBCModelConfig:
    """``LBCModule``'s arguments (observenet/lbc/system.py documents each)."""

    role: str = "teacher"  # teacher (the privileged view) | student (the lidar grid history)
    supervision: str = "expert"  # a student's: expert (LBC's phase 0) | teacher (phase 1, white-box)
    teacher: Optional[str] = None  # supervision=teacher: the teacher's checkpoint
    init_from: Optional[str] = None  # an LBC checkpoint whose weights start the training (phase 1 from phase 0)
    waypoints: int = 5  # future ego positions, frame_dt_s apart
    channels: List[int] = field(default_factory=lambda: [32, 64, 96])  # encoder widths
    lr: float = 1e-3
    max_shift_m: float = 1.0  # augmentation: the ego moved by up to this ...
    max_rotation_deg: float = 5.0  # ... and turned by up to this
    prior_sigma_m: Optional[float] = 4.0  # the heatmaps' straight-on prior (lbc/network.py); null: none
    prior_sigma_grows: bool = True  # the earlier waypoints' priors narrower in proportion to their time


@dataclass
class LBCTrainConfig:
    """``python -m observenet.lbc.train``: LBC's teacher or student on the dataset's windows."""

    data: DataConfig = field(default_factory=DataConfig)
    lbc: LBCModelConfig = field(default_factory=LBCModelConfig)
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(max_epochs=4))
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    frame_dt_s: float = WINDOW.frame_dt_s
    tau_i: int = WINDOW.tau_i  # the student's past frames (the teacher's view needs 3)
    seed: int = 0
    ckpt_path: Optional[str] = None  # "last": resume from <run_dir>/checkpoints/last.ckpt
    run_dir: Optional[str] = None  # null: Hydra's output directory


# -- World on Rails: python -m observenet.wor.train ----------------------------------------------

@dataclass
class WORTransitionsConfig:
    """``observenet.wor.config.TransitionSpec``'s fields (it documents each; the defaults are its)."""

    episodes: int = _WORTransitions.episodes
    steps_per_episode: int = _WORTransitions.steps_per_episode
    dt_s: float = _WORTransitions.dt_s
    max_hold_steps: int = _WORTransitions.max_hold_steps
    max_speed_mps: float = _WORTransitions.max_speed_mps
    seed: int = _WORTransitions.seed


@dataclass
class WOREgoFitConfig:
    """``observenet.wor.config.EgoFitConfig``'s fields (it documents each; the defaults are its)."""

    rollout_steps: int = _WOREgoFit.rollout_steps
    steps: int = _WOREgoFit.steps
    lr: float = _WOREgoFit.lr
    batch_size: Optional[int] = _WOREgoFit.batch_size
    seed: int = _WOREgoFit.seed
    frozen: List[str] = field(default_factory=lambda: list(_WOREgoFit.frozen))
    speed_weight: float = _WOREgoFit.speed_weight
    holdout_fraction: float = _WOREgoFit.holdout_fraction


@dataclass
class WORBackupConfig:
    """``observenet.wor.config.BackupConfig``'s fields; the defaults are ``VALUES_BACKUP``: the
    greedy driver's bins and actions (``DRIVER_BACKUP``) on 1.6 m cells."""

    dt_s: float = _WORBackup.dt_s
    discount: float = _WORBackup.discount
    stride: int = _WORBackup.stride
    rows: Optional[List[int]] = field(default_factory=lambda: None if _WORBackup.rows is None else list(_WORBackup.rows))
    cols: Optional[List[int]] = field(default_factory=lambda: None if _WORBackup.cols is None else list(_WORBackup.cols))
    n_speeds: int = _WORBackup.n_speeds
    max_speed_mps: float = _WORBackup.max_speed_mps
    n_headings: int = _WORBackup.n_headings
    max_heading_rad: float = _WORBackup.max_heading_rad
    n_steer: int = _WORBackup.n_steer
    max_steer_cmd: float = _WORBackup.max_steer_cmd
    target_speeds_mps: List[float] = field(default_factory=lambda: list(_WORBackup.target_speeds_mps))
    lane_half_width_m: float = _WORBackup.lane_half_width_m
    lane_weight: float = _WORBackup.lane_weight
    n_body_circles: int = _WORBackup.n_body_circles
    collision_margin_m: float = _WORBackup.collision_margin_m


@dataclass
class WORValuesConfig:
    """``observenet.wor.config.ValuesConfig``'s fields (it documents each; the defaults are its)."""

    steps: int = _WORValues.steps
    train_samples: int = _WORValues.train_samples
    val_samples: int = _WORValues.val_samples
    seed: int = _WORValues.seed
    shard_samples: int = _WORValues.shard_samples
    ref_speed_mps: Optional[float] = _WORValues.ref_speed_mps
    torch_threads: Optional[int] = _WORValues.torch_threads


@dataclass
class WORPolicyConfig:
    """``observenet.wor.config.PolicyConfig``'s fields (it documents each; the defaults are its)."""

    channels: List[int] = field(default_factory=lambda: list(_WORPolicy.channels))
    hidden: int = _WORPolicy.hidden
    lr: float = _WORPolicy.lr
    temperature: float = _WORPolicy.temperature
    brake_probability: float = _WORPolicy.brake_probability


@dataclass
class WORTrainConfig:
    """``python -m observenet.wor.train``: a stage of World on Rails (``observenet.wor.training``)."""

    # ego_model: random-action transitions and the ego model's fit; values: the backup's action
    # values for dataset windows; policy: the distilled policy trained on them
    stage: str = "ego_model"
    transitions: WORTransitionsConfig = field(default_factory=WORTransitionsConfig)
    fit: WOREgoFitConfig = field(default_factory=WOREgoFitConfig)
    out_dir: Optional[str] = None  # ego_model's / values' output; null: $OBSERVENET_CACHE/wor/<stage>/<digest>
    transitions_dir: Optional[str] = None  # null: $OBSERVENET_CACHE/wor/transitions/<digest of transitions>
    progress_bar: bool = True
    # values and policy: the dataset (format 2) and its windows
    data: DataConfig = field(default_factory=DataConfig)
    frame_dt_s: float = WINDOW.frame_dt_s  # the windows' frame spacing = the backup's step
    tau_i: int = WINDOW.tau_i  # the policy's past lidar frames
    backup: WORBackupConfig = field(default_factory=WORBackupConfig)
    values: WORValuesConfig = field(default_factory=WORValuesConfig)
    ego_params: Optional[str] = None  # values: a fitted ego_params.json (or its directory); null: nominal eq. 2
    # policy: the values it distils (null: the values stage's cache of the same settings), the
    # network, and its Lightning training in run_dir (ckpt_path=last resumes it)
    values_dir: Optional[str] = None
    policy: WORPolicyConfig = field(default_factory=WORPolicyConfig)
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(max_epochs=20, limit_train_batches=1.0,
                                                                         limit_val_batches=1.0))
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    seed: int = 0
    ckpt_path: Optional[str] = None  # "last": resume from <run_dir>/checkpoints/last.ckpt
    run_dir: Optional[str] = None  # null: Hydra's output directory


# -- value checks the schemas cannot express ---------------------------------------------------

def _did_you_mean(name: str, known, prefix: str = "") -> str:
    match = difflib.get_close_matches(name, list(known), n=1)
    return f"; did you mean {prefix}{match[0]}?" if match else ""


def check_keys(c: Mapping, schema: type, prefix: str = "") -> None:
    """Keys of ``c`` that the dataclass ``schema`` lacks (Hydra lets ``+key=value`` add them to a
    structured config, and nothing would read them); free-form ``Dict`` fields are not entered."""
    known = [f.name for f in dataclasses.fields(schema)]
    defaults = schema()
    for name, value in c.items():
        key = f"{prefix}{name}"
        if name not in known:
            hint = _did_you_mean(name, known, prefix)
            if schema is TrainerConfig and name in _trainer_params():
                hint = f"; pass Lightning's {name} as trainer.extra.{name}"
            fail(key, value, f"unknown key{hint} (keys: {', '.join(known)})")
        sub = getattr(defaults, name)
        if dataclasses.is_dataclass(sub) and isinstance(value, Mapping):
            check_keys(value, type(sub), f"{key}.")


def check_on_policy(d: Mapping) -> None:
    """``data.on_policy_data`` names generated datasets; ``data.drop_before_collision_s`` >= 0."""
    cut = d["drop_before_collision_s"]
    if not (is_number(cut) and cut >= 0):
        fail("data.drop_before_collision_s", cut, "must be >= 0 s")
    for path in d["on_policy_data"]:
        if not (Path(path).expanduser() / "meta.json").is_file():
            fail("data.on_policy_data", path, "no dataset there (no meta.json): generate it with "
                 "python -m observenet.data.generate driver=<closed-loop driver> out_dir=<dir>")


def check_grid(grid: Mapping, key: str = "grid"):
    """``GridSpec(**grid)`` with the errors naming ``<key>.<field>``; returns the GridSpec."""
    known = {f.name: f.default for f in dataclasses.fields(GridSpec)}
    for name, value in grid.items():
        if name not in known:
            fail(f"{key}.{name}", value,
                  f"unknown key{_did_you_mean(name, known, f'{key}.')} (keys: {', '.join(known)})")
    g = {**known, **grid}
    for name in ("size_m", "resolution_m"):
        if not (is_number(g[name]) and g[name] > 0):
            fail(f"{key}.{name}", g[name], "must be > 0 m")
    if not is_number(g["forward_offset_m"]):
        fail(f"{key}.forward_offset_m", g["forward_offset_m"], "must be a finite number of m")
    try:
        return GridSpec(**grid)
    except ValueError:  # what is left: size_m / resolution_m is not a whole number of cells
        fail(f"{key}.size_m", g["size_m"], f"must be a whole multiple of {key}.resolution_m={g['resolution_m']!r} "
              f"(a whole number of cells, got {g['size_m'] / g['resolution_m']:g})")


# Lightning Trainer arguments train() sets itself: not allowed in trainer.extra.
_SET_BY_TRAIN = {"default_root_dir": "run_dir", "callbacks": "callbacks.*", "logger": "logger.name",
                 "enable_progress_bar": "callbacks.progress_bar"}


def _trainer_params() -> list[str]:
    import inspect

    from lightning import Trainer
    return [p for p in inspect.signature(Trainer.__init__).parameters if p != "self"]


def _lightning_choices() -> dict[str, list[str]]:
    """Lightning's own lists of accelerator, strategy and precision names."""
    import inspect
    import typing

    from lightning import Trainer
    from lightning.pytorch.accelerators import AcceleratorRegistry
    from lightning.pytorch.strategies import StrategyRegistry

    def literals(t):
        args = typing.get_args(t)
        return [str(a) for a in args] if typing.get_origin(t) is typing.Literal else \
            [x for a in args for x in literals(a)]

    precision = inspect.signature(Trainer.__init__).parameters["precision"].annotation
    return {"accelerator": ["auto", *sorted({"gpu", *AcceleratorRegistry.available_accelerators()})],
            "strategy": ["auto", *StrategyRegistry.available_strategies()],
            "precision": list(dict.fromkeys(literals(precision)))}


def _batches(v) -> bool:  # Lightning's limit_*_batches: a fraction in [0, 1] or a count
    return v is None or (is_number(v) and (0 <= v <= 1 or (v > 1 and float(v).is_integer())))


def _duration(v) -> bool:  # val_check_interval as a time: 'DD:HH:MM:SS' or timedelta kwargs
    import datetime
    try:
        if isinstance(v, str):
            d, h, m, s = (int(x) for x in v.split(":"))
            v = {"days": d, "hours": h, "minutes": m, "seconds": s}
        return isinstance(v, Mapping) and datetime.timedelta(**v).total_seconds() > 0
    except (TypeError, ValueError):
        return False


BATCHES = "a fraction in [0.0, 1.0] or a batch count >= 1"
# trainer keys and common Lightning Trainer arguments (trainer.extra): (test of a value, what is
# allowed). accelerator, strategy, precision and devices: in check_trainer, against Lightning's lists.
TRAINER_ARGS: dict[str, tuple] = {
    "max_epochs": (lambda v: is_int(v) and (v >= 1 or v == -1), "must be >= 1 (or -1)"),
    "num_nodes": (lambda v: is_int(v) and v >= 1, "an integer >= 1"),
    "limit_train_batches": (_batches, BATCHES),
    "limit_val_batches": (_batches, BATCHES),
    "limit_test_batches": (_batches, BATCHES),
    "limit_predict_batches": (_batches, BATCHES),
    "overfit_batches": (_batches, BATCHES),
    "val_check_interval": (lambda v: v is None or (is_number(v) and (0 < v <= 1 or (v > 1 and float(v).is_integer())))
                           or _duration(v),
                           "a fraction of the epoch in (0.0, 1.0], a batch count >= 1, or a duration "
                           "'DD:HH:MM:SS' or {minutes: N}"),
    "log_every_n_steps": (lambda v: v is None or (is_int(v) and v >= 0), "0 (no step logging) or an integer >= 1"),
    "gradient_clip_val": (lambda v: v is None or (is_number(v) and v >= 0), "null or a number >= 0 (0: no clipping)"),
    "gradient_clip_algorithm": (lambda v: v in (None, "norm", "value"), "null, norm or value"),
    "fast_dev_run": (lambda v: isinstance(v, bool) or (is_int(v) and v >= 0), "true, false or a batch count >= 0"),
    "deterministic": (lambda v: v in (True, False, None, "warn"), "true, false or warn"),
    "num_threads": (lambda v: v is None or (is_int(v) and v >= 1), "null or an integer >= 1"),
    "max_steps": (lambda v: is_int(v) and v >= -1, "-1 (no limit) or an integer >= 0"),
    "min_steps": (lambda v: v is None or (is_int(v) and v >= 0), "null or an integer >= 0"),
    "min_epochs": (lambda v: v is None or (is_int(v) and v >= 0), "null or an integer >= 0"),
    "accumulate_grad_batches": (lambda v: is_int(v) and v >= 1, "an integer >= 1"),
    "check_val_every_n_epoch": (lambda v: v is None or (is_int(v) and v >= 1), "null or an integer >= 1"),
    "num_sanity_val_steps": (lambda v: v is None or (is_int(v) and v >= -1), "null, -1 (all) or an integer >= 0"),
    "reload_dataloaders_every_n_epochs": (lambda v: is_int(v) and v >= 0, "an integer >= 0"),
    "enable_checkpointing": (lambda v: v in (True, None), "true (train() always adds its checkpoint callbacks)"),
    "barebones": (lambda v: v is False, "false (train() logs and checkpoints, which barebones forbids)"),
}


def _check_devices(v, accelerator: str) -> None:
    if isinstance(v, str) and v.strip().lstrip("-").isdigit():
        v = int(v)
    if accelerator == "cpu":
        ok = v == "auto" or (is_int(v) and v >= 1)
        allowed = "'auto' or a process count >= 1 with trainer.accelerator='cpu'"
    else:
        if isinstance(v, str) and v != "auto":  # "0,1": device indices
            try:
                v = [int(x) for x in v.split(",") if x.strip()]
            except ValueError:
                pass
        ok = v == "auto" or (is_int(v) and (v >= 1 or v == -1)) or (
            isinstance(v, (list, tuple)) and len(v) > 0 and all(is_int(i) and i >= 0 for i in v)
            and len(set(v)) == len(v))
        allowed = "'auto', a device count >= 1, -1 (all) or a list of device indices such as [0, 1]"
    if not ok:
        fail("trainer.devices", v, allowed)


def check_trainer(t: Mapping) -> None:
    """The ``trainer`` group against Lightning's ``Trainer``: the values of the ``TrainerConfig``
    keys and, in ``trainer.extra``, that each key is a ``Trainer`` argument train() does not set
    itself (values of the common ones are checked too)."""
    choices = _lightning_choices()
    for name in ("accelerator", "strategy", "precision"):
        if name == "precision" and str(t.get(name)) == "auto":  # resolved by train(): precision.training_precision
            continue
        if name in t and str(t[name]) not in choices[name]:
            value = t[name]
            fail(f"trainer.{name}", value,
                  f"choose from {', '.join(choices[name])}{_did_you_mean(str(value), choices[name])}")
    if "devices" in t:
        _check_devices(t["devices"], str(t.get("accelerator", "auto")))
    params = _trainer_params()
    own = [f.name for f in dataclasses.fields(TrainerConfig)]
    for name, value in t.items():
        if name != "extra" and name in TRAINER_ARGS and not TRAINER_ARGS[name][0](value):
            fail(f"trainer.{name}", value, TRAINER_ARGS[name][1])
    for name, value in (t.get("extra") or {}).items():
        key = f"trainer.extra.{name}"
        if name in own:
            fail(key, value, f"set trainer.{name} instead (train() passes it to the Trainer itself)")
        if name in _SET_BY_TRAIN:
            fail(key, value, f"set by train() from {_SET_BY_TRAIN[name]}; remove it")
        if name not in params:
            match = difflib.get_close_matches(name, params, n=1)
            hint = (f"; did you mean trainer.{match[0]}?" if match[0] in own else
                    f"; did you mean trainer.extra.{match[0]}?") if match else ""
            fail(key, value, f"not a lightning.Trainer argument{hint}")
        if name in TRAINER_ARGS and not TRAINER_ARGS[name][0](value):
            fail(key, value, TRAINER_ARGS[name][1])


# ModelCheckpoint keeps the lowest value of its monitor (CheckpointConfig has no mode).
HIGHER_IS_BETTER = ("iou",)


def fit_metric_names(horizon_s: float, frame_dt_s: float, next_state_only: bool) -> list[str]:
    """The metrics ``ObserveNetModule`` logs during fit (training_step, validation_step,
    on_validation_epoch_end) with Lightning's ``epoch`` and ``step``: what a checkpoint can monitor."""
    from .data.dataset import horizon_frames
    from .model.metrics import step_key, steps_s

    losses = ("loss", "state_loss") if next_state_only else ("loss", "grid_loss", "state_loss")
    names = ["epoch", "step", *(f"{split}/{x}" for split in ("train", "val") for x in losses)]
    if not next_state_only:
        steps = steps_s(horizon_frames(horizon_s, frame_dt_s), frame_dt_s)
        names += [f"val/{m}@{step_key(t)}" for m in ("mse", "iou") for t in steps if t in (1.0, steps[-1])]
    return names


def check_monitor(c: Mapping) -> None:
    """``callbacks.checkpoint.monitor`` is a metric the module logs during fit, lower is better."""
    monitor = c["callbacks"]["checkpoint"]["monitor"]
    next_state_only = bool(c["ablation"]["next_state_only"])
    try:
        names = fit_metric_names(c["frame_dt_s"] if next_state_only else c["horizon_s"], c["frame_dt_s"],
                                 next_state_only)
    except (TypeError, ValueError):
        return  # a bad horizon_s / frame_dt_s: check_config names it
    names = [n for n in names if n.split("/")[-1].split("@")[0] not in HIGHER_IS_BETTER]
    if monitor not in names:
        fail("callbacks.checkpoint.monitor", monitor,
              f"a metric logged during fit, lower is better: {', '.join(names)}{_did_you_mean(monitor, names)}")


def check_train_config(c: Mapping) -> None:
    """What the ``TrainConfig`` schema cannot check: unknown ``+key`` overrides, ``data.grid``, the
    on-policy datasets, the
    ``trainer`` group and the checkpoint monitor. ``c``: a plain dict of the composed config."""
    check_keys(c, TrainConfig)
    check_grid(c["data"]["grid"], "data.grid")
    check_on_policy(c["data"])
    check_trainer(c["trainer"])
    check_monitor(c)


def register_configs() -> None:
    """Idempotent; runs on import so that ``@hydra.main`` entry points find the schemas."""
    cs = ConfigStore.instance()
    cs.store(name="generate_schema", node=GenerateConfig)
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    cs.store(name="lbc_schema", node=LBCTrainConfig)
    cs.store(name="wor_schema", node=WORTrainConfig)


register_configs()
