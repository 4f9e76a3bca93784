"""World on Rails' drivers: ``wor_values``, the action values with privileged input acted on
greedily, and ``wor``, the distilled policy on the lidar grid history (``WORDriver``, at the end).

Every tick the driver runs ``bellman_backup`` from the ego's present state, on what the world
on rails assumption gives it:

    vehicles  every other vehicle's footprint now and at each of the backup's ``steps`` steps
              ahead, where its script puts it (``observenet.predictors.scripted_footprints``,
              the oracle's ground truth), rasterised on the grid in the ego frame now
    road      the paved surface of every road of the layout (as LBC's privileged view draws it)
    route     the reference route around the ego (``observenet.drivers.path_in_ego_frame``)

and commands the best action at the ego's own state (``BackupResult.q_ego``):
``Command(v_mps=target_speed_mps, delta_rad=steer_cmd * max_steer_rad)``, a target of 0 being
the brake. Among actions of equal value the one that steers least wins, so a car whose every
action dies (all values 0) brakes straight. The ego's actions cannot change the traffic's
script: that is WOR's assumption, and why this driver is an upper bound for the distilled
policy, not a fair competitor of the lidar drivers.

``act_with_values(obs)`` returns the command and what the tick computed (``WORTick``); ``act``
is the same tick without it. The driver keeps no per-tick state: between ticks it holds only
the scenario it was reset with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from sim_pybullet.state import Command

from ..drivers import TickDiagnostics, _ClosedLoopDriver, _History, _Timer, path_in_ego_frame
from ..dynamics import VehicleLimits
from ..lbc.driver import student_input
from ..perception import GridSpec, rasterise_footprints
from .config import DRIVER_BACKUP, DRIVER_STEPS, BackupConfig
from .ego_model import EgoModel, EgoParams
from .policy import command
from .values import BackupDiagnostics, bellman_backup



@dataclass(frozen=True)
class WORTick:
    """What one tick computed: q (A,) the values of the actions at the ego's state; actions
    (A, 2) ``[steer_cmd, target_speed_mps]``; best: the chosen action's index; backup: the
    backup's ``BackupDiagnostics``; compute_ms: the tick's wall time (inputs and backup)."""

    q: np.ndarray
    actions: np.ndarray
    best: int
    backup: BackupDiagnostics
    compute_ms: float


class WORValuesDriver:
    """The backup on privileged input each tick, then its greedy action (module docstring).

    model: the ego's forward model (default: eq. 2 at the nominal ``VehicleLimits``); config,
    steps: the backup's settings and its number of steps; grid: the input grid (the crop of
    ``config`` is in its cells); torch_threads: torch's intra-op threads while the driver runs
    (None: torch's default).
    """

    name = "wor_values"
    needs_lidar = False

    def __init__(self, model: EgoModel | None = None, *, config: BackupConfig = DRIVER_BACKUP,
                 steps: int = DRIVER_STEPS, grid: GridSpec = GridSpec(), torch_threads: int | None = 1):
        if not (isinstance(steps, int) and steps >= 1):
            raise ValueError(f"steps={steps!r}: must be an integer >= 1")
        self.model = (model or EgoModel()).eval()
        self.config, self.steps, self.grid = config, steps, grid
        self.torch_threads = torch_threads
        self.scenario = None

    def reset(self, scenario) -> None:
        self.scenario = scenario
        self.roads = np.array([r.polygon() for r in scenario.world.layout.roads]).reshape(-1, 4, 2)
        self.body = VehicleLimits.from_params(scenario.ego.params)

    def act(self, obs) -> Command:
        return self.act_with_values(obs)[0]

    def act_with_values(self, obs) -> tuple[Command, WORTick]:
        from ..drivers import ego_pose
        from ..predictors import scripted_footprints

        if self.scenario is None:
            raise RuntimeError(f"{self.name}: reset(scenario) first (the driver reads the scripted traffic)")
        if self.torch_threads is not None and torch.get_num_threads() != self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        t0 = time.perf_counter()
        ego, cfg = obs.ego, self.config
        pose = ego_pose(ego)
        times = obs.t_s + cfg.dt_s * np.arange(self.steps + 1)
        vehicles = np.stack([rasterise_footprints(c, pose, self.grid)
                             for c in scripted_footprints(self.scenario.traffic, obs.t_s, times)])
        road = rasterise_footprints(self.roads, pose, self.grid)
        route = path_in_ego_frame(obs.route, ego)
        res = bellman_backup(vehicles, road, route, obs.ref_speed_mps, max(float(ego.v_mps), 0.0), self.model,
                             self.grid, cfg, self.body)
        q = res.q_ego.numpy().astype(np.float64)
        best = int(np.argmax(q - 1e-6 * np.abs(res.actions[:, 0])))  # ties: the least steering
        steer, target = res.actions[best]
        command = Command(v_mps=float(target), delta_rad=float(steer) * self.body.max_steer_rad)
        return command, WORTick(q, res.actions, best, res.diagnostics, (time.perf_counter() - t0) * 1e3)


def wor_values_driver(ego_params: str | None = None, **kwargs) -> WORValuesDriver:
    """The driver on the fitted ``ego_params.json`` at ``ego_params`` (a file, or the directory
    ``python -m observenet.wor.train stage=ego_model`` wrote it to); None: eq. 2 at the nominal
    ``VehicleLimits``."""
    from .training import load_ego_params

    params = EgoParams.nominal() if ego_params is None else load_ego_params(ego_params)
    return WORValuesDriver(EgoModel(params), **kwargs)


class WORDriver(_ClosedLoopDriver):
    """``wor``: the distilled policy (``observenet.wor.policy.WORPolicyModule``) driven as WOR
    drives it. Plain DWA while the history fills (the policy's ``tau_i`` frames, as LBC's
    student); then every tick the policy's distribution over the actions on the student's input
    (``observenet.lbc.driver.student_input``) and ``observenet.wor.policy.command``:
    ``Command(v_mps=expected target speed, or 0 when P(brake) > brake_probability,
    delta_rad=expected steering command * max_steer_rad)``, straight to the car (no NMPC)."""

    phase = "wor"

    def __init__(self, module, *, name: str = "wor", torch_threads: int | None = 1, **kwargs):
        self.module = module.eval()
        hp = module.hparams
        super().__init__(name, grid=module.grid, **kwargs)
        self.history = _History(int(hp.tau_i), float(hp.frame_dt_s))
        self.actions = np.asarray(hp.actions, np.float64)
        self.brake_probability = float(hp.brake_probability)
        self.torch_threads = torch_threads

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.history.reset()

    def probs(self, image: np.ndarray, speed_mps: float) -> np.ndarray:
        """(A,) the policy's distribution on one input."""
        if self.torch_threads is not None and torch.get_num_threads() != self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        with torch.no_grad():
            logits = self.module(torch.from_numpy(image)[None], torch.tensor([speed_mps], dtype=torch.float32))
        return torch.softmax(logits[0].double(), -1).numpy()

    def _tick(self, obs) -> tuple[Command, TickDiagnostics]:
        grid = self.perceive(obs)
        path = path_in_ego_frame(obs.route, obs.ego)
        x = student_input(self.history, obs, grid, self.grid)
        if x is None:  # history not full yet: plain DWA
            self.stats.counters["warmup_ticks"] += 1
            plan, candidates = self.plain_dwa(obs, grid, path)
            return self.track(obs, plan), TickDiagnostics(grid, path, candidates, plan, None, "warmup")
        with _Timer(self.stats, "predict"):
            probs = self.probs(*x)
        steer, speed, brake = command(probs, self.actions, self.brake_probability)
        if speed == 0.0:
            self.stats.counters["brake_ticks"] += 1
        return (Command(v_mps=speed, delta_rad=steer * self.limits.max_steer_rad),
                TickDiagnostics(grid, path, None, None, None, self.phase))


def wor_driver(ckpt: str, **kwargs) -> WORDriver:
    """The ``wor`` driver of the policy checkpoint or shipped name ``ckpt``."""
    from .policy import WORPolicyModule

    return WORDriver(WORPolicyModule.load(ckpt), **kwargs)


__all__ = ["DRIVER_BACKUP", "DRIVER_STEPS", "WORDriver", "WORTick", "WORValuesDriver", "wor_driver",
           "wor_values_driver"]
