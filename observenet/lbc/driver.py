"""Learning by Cheating in the closed loop: the student on the lidar grid history, and the teacher
on the privileged view, each to waypoints and on to the car.

Both keep the project's front end and back end (``observenet.drivers``): plain DWA while the
history fills (the student's ``tau_i`` frames, the teacher's 1 s of traffic states), then every
tick the network's waypoints, tracked as ``observenet.lbc.control`` says (``control="nmpc"``:
TOPP-RA + NMPC, the default; ``"pid"``: LBC's circle fit).

The student's inputs come from ``observenet.memory.network_inputs``, the featurisation
ObserveNet's closed loop uses and that ``WindowDataset`` reproduces in training. The teacher's
come from the scenario it is reset with: its road outlines and every other vehicle's true state
(``observenet.data.privileged.privileged_bev``, the view generation records for training).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from sim_pybullet.state import Command

from ..data.privileged import VEHICLE_FRAMES_BACK, privileged_bev
from ..drivers import TickDiagnostics, _ClosedLoopDriver, _History, _Timer, path_in_ego_frame
from ..memory import network_inputs
from ..planning.profile import SpeedProfiler
from .control import circle_fit_command, waypoint_trajectory
from .system import LBCModule

CONTROLS = ("nmpc", "pid")


def student_input(history: _History, obs, grid: np.ndarray, spec) -> tuple[np.ndarray, float] | None:
    """A student's input this tick (``observenet.lbc.system.student_image`` of the closed loop):
    ``grid`` pushed into ``history``, then ((tau_i + 1, H, W) float32 the warped lidar history and
    the route raster on ``spec``, the ego's speed), or None while the history fills."""
    ego = obs.ego
    memory = history.push(obs.t_s, grid, np.array([ego.x_m, ego.y_m, ego.v_mps, ego.phi_rad]))
    if memory is None:
        return None
    grids, states, route = network_inputs(memory, obs.route.points, spec)
    return np.concatenate([grids, route[None]]), float(states[-1, 2])


class LBCDriver(_ClosedLoopDriver):
    """``module``'s waypoints each tick (a student, or with ``role="teacher"`` the teacher)."""

    phase = "lbc"

    def __init__(self, module: LBCModule, *, name: str | None = None, control: str = "nmpc",
                 torch_threads: int | None = 1, **kwargs):
        if control not in CONTROLS:
            raise ValueError(f"control={control!r}: choose from {', '.join(CONTROLS)}")
        self.module = module.eval()
        hp = module.hparams
        self.teacher = hp.role == "teacher"
        super().__init__(name or ("lbc_teacher" if self.teacher else "lbc"), grid=module.grid, **kwargs)
        self.control = control
        self.dt_s = float(hp.frame_dt_s)
        self.history = _History(int(hp.tau_i), self.dt_s)
        self.profiler = SpeedProfiler(limits=self.limits)
        self.torch_threads = torch_threads
        self.scenario = None
        self.traffic: deque = deque(maxlen=max(VEHICLE_FRAMES_BACK) * self.history.stride + 1)

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.history.reset()
        self.traffic.clear()
        self.scenario = scenario
        self.roads = np.array([r.polygon() for r in scenario.world.layout.roads]).reshape(-1, 4, 2)
        self.body = scenario.ego.params  # every vehicle's body (one VehicleParams per scenario, as recorded)

    def _image(self, obs, grid: np.ndarray) -> tuple[np.ndarray, float] | None:
        """(C, H, W) float32 input and the ego speed, or None while the history fills."""
        ego = obs.ego
        if self.teacher:
            if self.scenario is None:
                raise RuntimeError(f"{self.name}: reset(scenario) first (the teacher reads the true traffic)")
            self.traffic.append(np.array([[s.x_m, s.y_m, s.v_mps, s.phi_rad] for s in
                                          (a.vehicle.state() for a in self.scenario.traffic)]).reshape(-1, 4))
            if len(self.traffic) < self.traffic.maxlen:
                return None
            frames = np.stack([self.traffic[-1 - b * self.history.stride] for b in VEHICLE_FRAMES_BACK])
            bev = privileged_bev(frames, self.body, self.roads, obs.route.points,
                                 (ego.x_m, ego.y_m, ego.phi_rad), self.grid)
            return bev.astype(np.float32), ego.v_mps
        return student_input(self.history, obs, grid, self.grid)

    def waypoints(self, image: np.ndarray, speed_mps: float) -> np.ndarray:
        """(W, 2) ego-frame waypoints of one input."""
        if self.torch_threads is not None and torch.get_num_threads() != self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        with torch.no_grad():
            w = self.module(torch.from_numpy(image)[None], torch.tensor([speed_mps], dtype=torch.float32))
        return w[0].numpy().astype(np.float64)

    def _tick(self, obs) -> tuple[Command, TickDiagnostics]:
        grid = self.perceive(obs)
        path = path_in_ego_frame(obs.route, obs.ego)
        x = self._image(obs, grid)
        if x is None:  # history not full yet: plain DWA
            self.stats.counters["warmup_ticks"] += 1
            plan, candidates = self.plain_dwa(obs, grid, path)
            return self.track(obs, plan), TickDiagnostics(grid, path, candidates, plan, None, "warmup")
        with _Timer(self.stats, "predict"):
            w = self.waypoints(*x)
        if self.control == "pid":
            return circle_fit_command(w, self.dt_s, self.limits), TickDiagnostics(grid, path, None, None, None,
                                                                                   self.phase)
        with _Timer(self.stats, "profile"):
            plan, fallback = waypoint_trajectory(w, self.dt_s, obs.ego.v_mps, self.profiler)
        if fallback:
            self.stats.counters["profile_fallbacks"] += 1
        return self.track(obs, plan), TickDiagnostics(grid, path, None, plan, None, self.phase)


def lbc_driver(ckpt: str, *, role: str, control: str = "nmpc", **kwargs) -> LBCDriver:
    """The driver of the LBC checkpoint ``ckpt``, which must be a ``role`` (teacher or student)."""
    module = LBCModule.load(ckpt)
    if module.hparams.role != role:
        raise ValueError(f"the checkpoint is LBC's {module.hparams.role}, this driver needs its {role}")
    return LBCDriver(module, control=control, name={"teacher": "lbc_teacher"}.get(role, "lbc_pid" if control == "pid"
                                                                               else "lbc"), **kwargs)


__all__ = ["CONTROLS", "LBCDriver", "lbc_driver", "student_input"]
