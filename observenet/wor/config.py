"""World on Rails' settings, defined once: the backup's grid and reward, the random-action
transitions and the ego model's fit. No torch here, so that the config checks import it cheaply;
``python -m observenet.wor.train``'s schema (``observenet.config.WORTrainConfig``) takes its
defaults from these classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from sim_pybullet.layout import LANE_WIDTH_M

from ..errors import is_int, is_number, need

# The ego model's parameters and the floors that keep a diverging fit physical (a wheelbase or
# gain of 0 divides by 0). ``observenet.wor.ego_model.EgoParams`` has one field per name.
PARAM_NAMES = ("wheelbase_m", "steer_gain", "accel_mps2", "decel_mps2", "speed_lag_s", "understeer_s2pm")
PARAM_FLOORS = (0.1, 0.01, 0.01, 0.01, 0.0, 0.0)


@dataclass(frozen=True)
class BackupConfig:
    """The state grid, the actions, the reward and the step of ``observenet.wor.values.bellman_backup``.

    rows, cols: the crop of the input grid the value grid covers, ``(start, stop)`` input cells
    (None: all), each a multiple of ``stride`` long. Other fields: see ``observenet.wor.values``.
    """

    dt_s: float = 0.5
    discount: float = 0.9
    stride: int = 2
    rows: Optional[tuple[int, int]] = None
    cols: Optional[tuple[int, int]] = None
    n_speeds: int = 4
    max_speed_mps: float = 12.0
    n_headings: int = 5
    max_heading_rad: float = 0.6
    n_steer: int = 5
    max_steer_cmd: float = 1.0
    target_speeds_mps: tuple[float, ...] = (0.0, 4.0, 8.0, 12.0)
    lane_half_width_m: float = LANE_WIDTH_M / 2
    lane_weight: float = 0.5
    n_body_circles: int = 3
    collision_margin_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dt_s", "max_speed_mps", "lane_half_width_m"):
            value = getattr(self, name)
            need(is_number(value) and value > 0, f"BackupConfig.{name}", value, "must be a finite number > 0")
        need(is_number(self.discount) and 0 < self.discount <= 1, "BackupConfig.discount", self.discount,
             "must lie in (0, 1]")
        need(is_number(self.lane_weight) and 0 <= self.lane_weight <= 1, "BackupConfig.lane_weight",
             self.lane_weight, "must lie in [0, 1]")
        need(is_number(self.max_heading_rad) and 0 <= self.max_heading_rad < math.pi, "BackupConfig.max_heading_rad",
             self.max_heading_rad, "must lie in [0, pi)")
        need(is_number(self.max_steer_cmd) and 0 < self.max_steer_cmd <= 1, "BackupConfig.max_steer_cmd",
             self.max_steer_cmd, "must lie in (0, 1] (a fraction of max_steer_rad)")
        need(is_number(self.collision_margin_m) and self.collision_margin_m >= 0, "BackupConfig.collision_margin_m",
             self.collision_margin_m, "must be >= 0 m")
        for name, low in (("stride", 1), ("n_speeds", 2), ("n_headings", 1), ("n_steer", 1), ("n_body_circles", 1)):
            value = getattr(self, name)
            need(is_int(value) and value >= low, f"BackupConfig.{name}", value, f"must be an integer >= {low}")
        targets = np.asarray(self.target_speeds_mps, dtype=np.float64)
        need(targets.ndim == 1 and len(targets) > 0 and bool(np.all(np.isfinite(targets)))
             and bool(np.all(targets >= 0)),
             "BackupConfig.target_speeds_mps", self.target_speeds_mps, "must be speeds >= 0 m/s")

    @property
    def speeds_mps(self) -> np.ndarray:
        """(S,) the speed bins, evenly spaced in [0, max_speed_mps]."""
        return np.linspace(0.0, self.max_speed_mps, self.n_speeds)

    @property
    def headings_rad(self) -> np.ndarray:
        """(K,) the heading bins in the ego frame at t, evenly spaced in [-max_heading_rad, max_heading_rad]."""
        return np.linspace(-self.max_heading_rad, self.max_heading_rad, self.n_headings)

    def actions(self) -> np.ndarray:
        """(A, 2) ``[steer_cmd, target_speed_mps]``: ``n_steer`` steering commands evenly spaced in
        [-max_steer_cmd, max_steer_cmd] times the target speeds, A = n_steer * len(target_speeds_mps), index
        ``i_steer * len(target_speeds_mps) + i_target``."""
        m = self.max_steer_cmd
        steer = np.linspace(-m, m, self.n_steer) if self.n_steer > 1 else np.zeros(1)
        s, v = np.meshgrid(steer, np.asarray(self.target_speeds_mps, np.float64), indexing="ij")
        return np.stack([s.ravel(), v.ravel()], -1)


# The backup the greedy driver (``wor_values``) runs each tick, and the ``values`` stage's default:
# the default grid cropped to x in [-6.4, 32) m, |y| < 9.6 m at 0.8 m (what 4 steps of 0.5 s at
# 12 m/s reach), and finer bins than BackupConfig's defaults so that the greedy action keeps the
# lane: 2 m/s speed bins, 0.2 rad heading bins over +-0.8 rad, 9 steering commands over half the
# steering range. The half range is what the simulator's steering-rate limit (0.7 rad/s) reaches
# within a step, which the ego model, with no steering state, cannot know: with the full range the
# greedy swerves overshoot and leave the road.
DRIVER_BACKUP = BackupConfig(stride=1, rows=(24, 72), cols=(52, 76), n_speeds=7, n_headings=9, max_heading_rad=0.8,
                             n_steer=9, max_steer_cmd=0.5, collision_margin_m=0.25)
DRIVER_STEPS = 4  # backup steps of DRIVER_BACKUP.dt_s: 2 s ahead
# The values stage's default: the driver's bins and actions on 1.6 m cells. On 30 dataset windows
# it picks the driver's best action in 80 % of them and gives up 0.02 of value (of 4.1) where it
# does not, at a tenth of the cost (0.1 s a sample against 1.2 s, docs/wor.md).
VALUES_BACKUP = replace(DRIVER_BACKUP, stride=2)


@dataclass(frozen=True)
class ValuesConfig:
    """The ``values`` stage (``observenet.wor.labels``): the backup's action values at the ego's
    own state for a seeded subset of a format-2 dataset's windows.

    steps: backup steps of ``BackupConfig.dt_s`` (the logged footprints reach ``steps * dt_s``
    ahead); train_samples / val_samples: windows drawn without replacement from the dataset's
    train / val split by ``numpy.random.default_rng(seed)`` (all of a split when it has fewer);
    shard_samples: samples per cache shard, the unit a killed run resumes at; ref_speed_mps: the
    reward's reference speed (None: each episode's recorded ``ego_speed_mps``, the scenario's
    reference speed); torch_threads: torch's intra-op threads (None: torch's default; on this
    2-core machine under load, 2 threads made a backup 7-10 times slower than 1, docs/wor.md).
    """

    steps: int = DRIVER_STEPS
    train_samples: int = 12_000
    val_samples: int = 1_000
    seed: int = 0
    shard_samples: int = 200
    ref_speed_mps: Optional[float] = None
    torch_threads: Optional[int] = 1

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("train_samples", 1), ("val_samples", 0), ("seed", 0), ("shard_samples", 1)):
            value = getattr(self, name)
            need(is_int(value) and value >= low, name, value, f"must be an integer >= {low}")
        need(self.ref_speed_mps is None or (is_number(self.ref_speed_mps) and self.ref_speed_mps > 0), "ref_speed_mps",
             self.ref_speed_mps, "null (each episode's own) or > 0 m/s")
        need(self.torch_threads is None or (is_int(self.torch_threads) and self.torch_threads >= 1), "torch_threads",
             self.torch_threads, "null or an integer >= 1")


@dataclass(frozen=True)
class PolicyConfig:
    """The distilled policy (``observenet.wor.policy``): a convolutional encoder of ``channels``
    (each a stride-2 stage of ``observenet.lbc.network``) on the lidar history and the route, the
    speed joined to its flattened features, ``hidden`` units, then one logit per action. It is
    trained by Adam at ``lr`` on KL(softmax(Q / temperature) || softmax(logits)). The driver
    brakes when the brake actions' probability exceeds ``brake_probability``."""

    channels: tuple[int, ...] = (16, 32, 48, 64, 64)
    hidden: int = 128
    lr: float = 1e-3
    temperature: float = 0.05
    brake_probability: float = 0.5

    def __post_init__(self) -> None:
        need(len(self.channels) >= 1 and all(is_int(c) and c >= 1 for c in self.channels), "channels",
             list(self.channels), "one or more integers >= 1 (encoder widths)")
        need(is_int(self.hidden) and self.hidden >= 1, "hidden", self.hidden, "must be an integer >= 1")
        for name in ("lr", "temperature"):
            value = getattr(self, name)
            need(is_number(value) and value > 0, name, value, "must be > 0")
        need(is_number(self.brake_probability) and 0 < self.brake_probability < 1, "brake_probability",
             self.brake_probability, "must lie in (0, 1)")


@dataclass(frozen=True)
class TransitionSpec:
    """Random-action driving of the ego alone on a flat, empty PyBullet ground
    (``observenet.wor.transitions``).

    episodes of ``steps_per_episode`` steps of ``dt_s`` each; each episode starts at a speed drawn
    uniformly in [0, max_speed_mps] and draws a random action, ``[steer_cmd, target_speed_mps]``
    uniform in [-1, 1] x [0, max_speed_mps], and holds it for 1 to ``max_hold_steps`` steps
    (uniform), then draws the next. Episode ``e`` draws from ``numpy.random.default_rng([seed, e])``,
    so one episode is the same whichever others ran before it.
    """

    episodes: int = 40
    steps_per_episode: int = 40
    dt_s: float = BackupConfig.dt_s  # the backup's step: the model is fitted at the step it runs at
    max_hold_steps: int = 3
    max_speed_mps: float = BackupConfig.max_speed_mps
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("episodes", "steps_per_episode", "max_hold_steps"):
            value = getattr(self, name)
            need(is_int(value) and value >= 1, name, value, "must be an integer >= 1")
        need(is_int(self.seed) and self.seed >= 0, "seed", self.seed, "must be an integer >= 0")
        need(is_number(self.max_speed_mps) and self.max_speed_mps > 0, "max_speed_mps", self.max_speed_mps,
             "must be > 0 m/s")
        need(is_number(self.dt_s) and self.dt_s > 0, "dt_s", self.dt_s, "must be > 0 s")


@dataclass(frozen=True)
class EgoFitConfig:
    """``observenet.wor.ego_model.fit_ego_model``: Adam on the rollout loss of windows of
    ``rollout_steps`` steps.

    steps, lr: Adam's steps and its learning rate (a cosine decays it to 5 % of lr); batch_size:
    windows per step (None: all), drawn by a ``torch.Generator`` seeded with ``seed``; frozen:
    parameter names kept at their initial values; speed_weight: the weight of an L1 term on the
    speed (0: WOR's loss, position and heading only); holdout_fraction: the episodes kept out of
    the fit, on which the report compares it with eq. 2 at the nominal parameters.
    """

    rollout_steps: int = 4
    steps: int = 400
    lr: float = 0.02
    batch_size: Optional[int] = None
    seed: int = 0
    frozen: tuple[str, ...] = ()
    speed_weight: float = 0.0
    holdout_fraction: float = 0.25

    def __post_init__(self) -> None:
        for name in ("rollout_steps", "steps"):
            value = getattr(self, name)
            need(is_int(value) and value >= 1, name, value, "must be an integer >= 1")
        need(is_number(self.lr) and self.lr > 0, "lr", self.lr, "must be > 0")
        need(self.batch_size is None or (is_int(self.batch_size) and self.batch_size >= 1), "batch_size",
             self.batch_size, "null (all windows) or an integer >= 1")
        need(is_int(self.seed) and self.seed >= 0, "seed", self.seed, "must be an integer >= 0")
        unknown = sorted(set(self.frozen) - set(PARAM_NAMES))
        need(not unknown, "frozen", list(self.frozen), f"unknown parameters {unknown}; known: {', '.join(PARAM_NAMES)}")
        need(is_number(self.speed_weight) and self.speed_weight >= 0, "speed_weight", self.speed_weight, "must be >= 0")
        need(is_number(self.holdout_fraction) and 0 < self.holdout_fraction < 1, "holdout_fraction",
             self.holdout_fraction, "must lie in (0, 1)")


__all__ = ["BackupConfig", "DRIVER_BACKUP", "DRIVER_STEPS", "EgoFitConfig", "PARAM_FLOORS", "PARAM_NAMES", "PolicyConfig",
           "TransitionSpec", "VALUES_BACKUP", "ValuesConfig"]
