"""The closed-loop drivers: the DWA baseline, ObserveNet Control, its ablations and an oracle.

Each implements ``sim_pybullet.runner.Driver`` (``reset(scenario)``, ``act(observation) ->
Command``) and shares one front end and one back end:

  perception  lidar scan -> ``Perception.occupancy`` -> (H, W) grid in the ego frame (the same
              call that dataset generation records, so the network sees what it was trained on)
  path        the reference route around the ego, in the ego frame
  NMPC        ``observenet.control.NMPC`` tracks the plan, in the world frame so that its warm
              start (the previous solution shifted by a tick) stays valid from tick to tick

and in between:

  DWADriver            DWA on the current grid (the paper's baseline)
  ObserveNetDriver     Augmented Memory -> ObserveNet -> EKF over the predicted states ->
                       temporal planner over past and predicted grids -> TOPP-RA profile
                       (``kalman=False``: the ``no_kalman`` ablation)
  NextStateDriver      the ``next_state_only`` ablation: the network's predicted next state is
                       the NMPC's reference (no temporal planner, no EKF)
  OracleDriver         the temporal planner on ground-truth future grids rendered from the
                       scripted traffic: an upper bound no paper anchor reports

The network's frames are every ``frame_dt_s``, the newest being the current tick (that is how
the dataset's windows are anchored): the driver keeps the last ``(tau_i - 1) * stride + 1`` ticks
and refills the ``AugmentedMemory`` with every ``stride``-th of them each tick. Until the history
is full (the first ``(tau_i - 1) * frame_dt_s``) the learned drivers plan with plain DWA.

Per-stage wall times (ms) of every tick are kept in ``stage_ms``; NMPC and profile fallbacks and
planner fallbacks are counted in ``counters``.

After each ``act`` a driver holds what a video of the tick needs (``observenet.eval.video``),
as references to what the tick computed anyway (no copies): ``last_grid`` (H, W) the current
occupancy, ``last_path`` (M, 2) the ego-frame reference path, ``last_candidates`` (S, T+1, 4)
the ego-frame candidate states of the DWA call that produced the plan (for the temporal
planner, those of its first step; None when no DWA ran this tick), ``last_plan`` and
``last_prediction`` (the learned drivers' ``(grids (K, H, W), states (K, 4) or None)``, kept
from the last tick that predicted).
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np

from sim_pybullet.state import Command

from .control import NMPC, NMPCConfig
from .data.dataset import to_frame
from .malloc import keep_freed_memory as _keep_freed_memory
from .dynamics import VehicleLimits
from .memory import AugmentedMemory
from .perception import GridSpec, Perception, PerceptionConfig, rasterise_footprints, sensor_to_ego, world_to_ego
from .planning import DWAConfig, DWAPlanner, EKFConfig, AckermannEKF, TemporalConfig, TemporalPlanner, Trajectory

PATH_BEHIND_M = 10.0  # reference path kept behind the ego
PATH_AHEAD_M = 80.0  # and ahead of it: beyond the DWA's 30 m look-ahead and the grid's 51 m


@dataclass
class DriverStats:
    """What a driver measured over an episode."""

    stage_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    counters: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def reset(self) -> None:
        self.stage_ms.clear()
        self.counters.clear()

    def summary(self) -> dict[str, float]:
        out = {f"{k}_ms_median": float(np.median(v)) for k, v in self.stage_ms.items() if v}
        out.update({f"{k}_ms_p95": float(np.percentile(v, 95)) for k, v in self.stage_ms.items() if v})
        out.update({k: int(v) for k, v in self.counters.items()})
        return out


class _Timer:
    def __init__(self, stats: DriverStats, name: str):
        self.stats, self.name = stats, name

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.stats.stage_ms[self.name].append((time.perf_counter() - self.t0) * 1e3)


def ego_pose(ego) -> np.ndarray:
    return np.array([ego.x_m, ego.y_m, ego.phi_rad])


def path_in_ego_frame(route, ego) -> np.ndarray:
    """(M, 2): the route's vertices from ``PATH_BEHIND_M`` behind to ``PATH_AHEAD_M`` ahead of
    the ego's projection, in the ego frame."""
    s0 = route.project(np.array([ego.x_m, ego.y_m])).s_m
    keep = (route.s >= s0 - PATH_BEHIND_M) & (route.s <= s0 + PATH_AHEAD_M)
    pts = route.points[keep]
    if len(pts) < 2:  # at the very end of the route: the last two vertices
        pts = route.points[-2:]
    return world_to_ego(pts, ego_pose(ego))


class _ClosedLoopDriver:
    """Front end (perception, path) and back end (NMPC) shared by every driver."""

    name = "base"
    needs_lidar = True

    def __init__(self, *, grid: GridSpec = GridSpec(), perception: PerceptionConfig = PerceptionConfig(),
                 dwa: DWAConfig = DWAConfig(), nmpc: NMPCConfig = NMPCConfig(),
                 limits: VehicleLimits = VehicleLimits()):
        self.grid = grid
        self.perception = Perception(grid, perception)
        self.limits = limits
        self.dwa = DWAPlanner(dwa, limits, grid)
        self.nmpc = NMPC(nmpc, limits)
        self.stats = DriverStats()
        self.last_plan: Trajectory | None = None  # ego frame of the tick that made it
        self.last_grid: np.ndarray | None = None  # (H, W) occupancy of the last tick
        self.last_candidates: np.ndarray | None = None  # (S, T+1, 4) ego frame, the plan's DWA call
        self.last_path: np.ndarray | None = None  # (M, 2) ego-frame reference path

    def reset(self, scenario) -> None:
        self.nmpc.reset()
        self.stats.reset()
        self.last_plan = None
        self.last_grid = self.last_candidates = self.last_path = None

    def perceive(self, obs) -> np.ndarray:
        with _Timer(self.stats, "perception"):
            scan = obs.scan
            self.last_grid = self.perception.occupancy(sensor_to_ego(scan.points, scan.mount_xyz))
            return self.last_grid

    def track(self, obs, plan: Trajectory) -> Command:
        """NMPC on ``plan`` (ego frame of this tick), solved in the world frame."""
        self.last_plan = plan
        with _Timer(self.stats, "nmpc"):
            result = self.nmpc.control(obs.ego, plan.to_world(ego_pose(obs.ego)), obs.steering_rad)
        if result.fallback is not None:
            self.stats.counters[f"nmpc_fallback_{result.fallback}"] += 1
            self.stats.counters["nmpc_fallbacks"] += 1
        return result.command

    def plain_dwa(self, obs, grid: np.ndarray, path: np.ndarray) -> Trajectory:
        with _Timer(self.stats, "dwa"):
            res = self.dwa.plan(obs.ego.v_mps, grid, path, delta_rad=obs.steering_rad,
                                target_speed_mps=obs.ref_speed_mps)
        if res.fallback:
            self.stats.counters["planner_fallbacks"] += 1
        self.last_candidates, self.last_path = res.candidates, path
        return res.trajectory

    def act(self, obs) -> Command:
        t0 = time.perf_counter()
        self.last_candidates = None  # set again by this tick's DWA call, if any
        command = self._act(obs)
        self.stats.stage_ms["tick"].append((time.perf_counter() - t0) * 1e3)
        return command

    def _act(self, obs) -> Command:
        raise NotImplementedError


class DWADriver(_ClosedLoopDriver):
    """The baseline: DWA on the current grid, then the NMPC."""

    name = "dwa"

    def _act(self, obs) -> Command:
        grid = self.perceive(obs)
        return self.track(obs, self.plain_dwa(obs, grid, path_in_ego_frame(obs.route, obs.ego)))


class _History:
    """The last ``(tau_i - 1) * stride + 1`` ticks; ``memory()`` refills an AugmentedMemory with
    every ``stride``-th of them, the newest being the current tick."""

    def __init__(self, tau_i: int, frame_dt_s: float, tick_dt_s: float = 0.1):
        self.memory_ = AugmentedMemory(tau_i, frame_dt_s, tick_dt_s)
        self.stride = self.memory_.stride
        self.ticks: deque = deque(maxlen=(tau_i - 1) * self.stride + 1)

    def reset(self) -> None:
        self.ticks.clear()

    def push(self, t_s: float, grid: np.ndarray, state: np.ndarray) -> AugmentedMemory | None:
        self.ticks.append((t_s, grid, state))
        if len(self.ticks) < self.ticks.maxlen:
            return None
        self.memory_.reset()
        for t, g, s in list(self.ticks)[::self.stride]:
            self.memory_.push(t, g, s)
        return self.memory_


class ObserveNetDriver(_ClosedLoopDriver):
    """ObserveNet Control: memory -> prediction -> EKF -> temporal planner -> profile -> NMPC.

    module: a trained ``ObserveNetModule`` (``ObserveNetModule.load(path)``), or any object
    with ``predict(memory, route, precision=) -> (grids (K, H, W), states (K, 4))`` and
    ``hparams`` holding ``tau_i`` and ``frame_dt_s``.
    kalman: False is the ``no_kalman`` ablation.
    predict_precision: "32", or "bf16" (``ObserveNetModule.predict``'s bfloat16 autocast).
    predict_prior_flow: None (the flow the model was trained with), or a flow of
    ``motion.FLOWS`` for its motion prior (``ObserveNetModule.predict``'s ``prior_flow``).
    predict_backend: "torch", or "onnxruntime" (``ObserveNetModule.predict``'s ONNX Runtime
    forward: the same outputs to float32 rounding in about half the time; float32 only).
    torch_threads: intra-op threads of the prediction (torch's setting is process-wide); one
    thread is the fastest for a single window, and parallel episodes run in separate processes.
    keep_freed_memory: glibc's malloc keeps the prediction's freed temporaries mapped for the
    next tick instead of faulting in fresh pages every tick (``observenet.malloc``; also
    process-wide; where the heap's layout made a process fault, a 10-12 ms forward became 8.5-9 ms).
    """

    name = "observenet"

    def __init__(self, module, *, kalman: bool = True, temporal: TemporalConfig = TemporalConfig(),
                 ekf: EKFConfig = EKFConfig(), profile=None, torch_threads: int | None = 1,
                 predict_precision: str = "32", predict_prior_flow: str | None = None,
                 predict_backend: str = "torch", keep_freed_memory: bool = True, **kwargs):
        super().__init__(**kwargs)
        if torch_threads:
            import torch
            torch.set_num_threads(int(torch_threads))
        if keep_freed_memory:
            _keep_freed_memory()
        from .planning import SpeedProfiler  # toppra: imported only by the drivers that profile

        self.module = module
        self.tau_i = int(module.hparams.tau_i)
        self.frame_dt_s = float(module.hparams.frame_dt_s)
        self.kalman = kalman
        # passed only when set, so that stand-in modules with predict(memory, route, precision=) still work
        self.predict_kwargs = {"precision": predict_precision}
        if predict_prior_flow is not None:
            self.predict_kwargs["prior_flow"] = predict_prior_flow
        if predict_backend != "torch":
            self.predict_kwargs["backend"] = predict_backend
            if hasattr(module, "onnx_forward"):  # the export (seconds) now, not in the first tick's time
                module.onnx_forward()
        self.temporal = TemporalPlanner(temporal, self.dwa)
        self.ekf = AckermannEKF(ekf, self.limits)
        self.profiler = SpeedProfiler(profile, self.limits) if profile is not None else SpeedProfiler(limits=self.limits)
        self.history = _History(self.tau_i, self.frame_dt_s)
        if kalman is False:
            self.name = "no_kalman"
        self.last_prediction: tuple | None = None

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.history.reset()
        self.last_prediction = None

    def _act(self, obs) -> Command:
        grid = self.perceive(obs)
        ego = obs.ego
        path = self.last_path = path_in_ego_frame(obs.route, ego)
        memory = self.history.push(obs.t_s, grid, np.array([ego.x_m, ego.y_m, ego.v_mps, ego.phi_rad]))
        if memory is None:  # history not full yet: plain DWA
            self.stats.counters["warmup_ticks"] += 1
            return self.track(obs, self.plain_dwa(obs, grid, path))
        with _Timer(self.stats, "predict"):
            pred_grids, pred_states = self.module.predict(memory, obs.route.points, **self.predict_kwargs)
        self.last_prediction = (pred_grids, pred_states)
        return self.plan_and_track(obs, memory, path, pred_grids, pred_states)

    def plan_and_track(self, obs, memory, path, pred_grids, pred_states) -> Command:
        ego = obs.ego
        start = np.array([0.0, 0.0, ego.v_mps, 0.0])
        if pred_states is not None and self.kalman:
            with _Timer(self.stats, "ekf"):
                pred_states = self.ekf.smooth(pred_states, self.frame_dt_s, start, obs.steering_rad)
        _, states_w, times = memory.frames()
        past_grids = memory.frames_in(spec=self.grid)
        past_states = to_frame(np.asarray(states_w, np.float64), ego_pose(ego))
        with _Timer(self.stats, "temporal"):
            res = self.temporal.plan(pred_grids, path, self.frame_dt_s, state=start, delta_rad=obs.steering_rad,
                                     past_grids=past_grids, past_states=past_states,
                                     past_times_s=times - obs.t_s, predicted_states=pred_states,
                                     target_speed_mps=obs.ref_speed_mps)
        self.stats.counters["planner_fallbacks"] += int(res.n_fallback)
        self.last_candidates = res.steps[0].candidates if res.steps else None
        desired = res.desired
        with _Timer(self.stats, "profile"):
            prof = self.profiler.profile(desired.states[:, :2], ego.v_mps, v_cap_mps=desired.states[:, 2])
        if prof.fallback:
            self.stats.counters["profile_fallbacks"] += 1
        plan = prof.to_trajectory() if prof.t_s[-1] > 0 else desired
        return self.track(obs, plan)


class NextStateDriver(ObserveNetDriver):
    """The ``next_state_only`` ablation: the predicted state at ``t + frame_dt_s`` is the NMPC
    reference, straight from the network (a module trained with ``next_state_only``)."""

    name = "next_state_only"

    def plan_and_track(self, obs, memory, path, pred_grids, pred_states) -> Command:
        ego = obs.ego
        nxt = np.asarray(pred_states[0], np.float64)
        plan = Trajectory(t_s=np.array([0.0, self.frame_dt_s]),
                          states=np.stack([np.array([0.0, 0.0, ego.v_mps, 0.0]), nxt]))
        return self.track(obs, plan)


class _WeightlessPredictor:
    """What the drivers without a network stand in for ``ObserveNetModule``: its ``hparams``
    (``tau_i``, ``frame_dt_s``), ``K`` frames to predict and the grid."""

    def __init__(self, tau_i: int, frame_dt_s: float, horizon_s: float, grid: GridSpec):
        from types import SimpleNamespace
        self.hparams = SimpleNamespace(tau_i=tau_i, frame_dt_s=frame_dt_s)
        self.k = int(round(horizon_s / frame_dt_s))
        self.grid = grid


class _GroundTruthFuture(_WeightlessPredictor):
    """``predict`` of the oracle: future grids rendered from the traffic's scripted future
    (footprints at their planned positions), no states. ``causal=True`` (the ``oracle_cv``
    driver): only the agents whose body is on the grid now, each carried on at its current speed
    and heading: perfect perception, no knowledge of what the traffic will do or of what is out
    of view."""

    def __init__(self, tau_i: int, frame_dt_s: float, horizon_s: float, grid: GridSpec, causal: bool = False):
        super().__init__(tau_i, frame_dt_s, horizon_s, grid)
        self.causal = causal
        self.scenario = None

    def predict(self, memory, route, precision: str = "32"):  # exact: precision does not apply
        _, states, times = memory.frames()
        t_now, pose = float(times[-1]), np.asarray(states[-1], np.float64)[[0, 1, 3]]
        ahead_s = self.hparams.frame_dt_s * np.arange(1, self.k + 1)
        taus = t_now + ahead_s
        corners = np.zeros((self.k, 0, 4, 2))  # (K, agents, 4, 2) world-frame footprints
        for agent in self.scenario.traffic:  # a handful of agents
            st = agent.vehicle.state()
            footprint = agent.vehicle.params.footprint
            if self.causal:
                if not rasterise_footprints(footprint(st.x_m, st.y_m, st.phi_rad)[None], pose, self.grid).any():
                    continue  # out of view
                pts = np.array([st.x_m, st.y_m]) + np.outer(st.v_mps * ahead_s, [np.cos(st.phi_rad), np.sin(st.phi_rad)])
                heads = np.full(self.k, st.phi_rad)
            else:
                shift = agent.route.project(np.array([st.x_m, st.y_m])).s_m - float(agent.profile.distance(t_now))
                pts = agent.planned_xy(taus, s0_m=shift)
                heads = agent.route.heading_at(shift + agent.profile.distance(taus))
            fp = np.stack([footprint(x, y, float(h)) for (x, y), h in zip(pts, heads)])
            corners = np.concatenate([corners, fp[:, None]], 1)
        out = np.stack([rasterise_footprints(c, pose, self.grid) for c in corners]).astype(np.float32)
        return out, None


class _ConstantVelocityFuture(_WeightlessPredictor):
    """``predict`` of the constant-velocity driver: every occupied cell of the newest observed
    grid moved on by its optical flow between the two newest frames (the motion prior's and the
    prediction metrics' ``const_vel`` baseline, ``perception.motion.constant_velocity``), no states."""

    def __init__(self, tau_i: int, frame_dt_s: float, horizon_s: float, grid: GridSpec, flow: str):
        from .perception.motion import FLOWS
        if flow not in FLOWS:
            raise ValueError(f"ConstantVelocityDriver flow={flow!r}; choose from {', '.join(FLOWS)}")
        super().__init__(tau_i, frame_dt_s, horizon_s, grid)
        self.flow = flow

    def predict(self, memory, route, precision: str = "32"):  # numpy: precision does not apply
        from .perception.motion import constant_velocity
        return constant_velocity(memory.frames_in(spec=self.grid), self.k, self.flow).astype(np.float32), None


class ConstantVelocityDriver(ObserveNetDriver):
    """The temporal planner on constant-velocity predictions: ObserveNet Control with the network
    replaced by the classic occupancy-forecasting baseline (no predicted states, so no EKF and
    no state prior). Between DWA (no prediction) and the oracle (the true future), it shows how
    much of ObserveNet Control's result comes from the learned prediction and how much from the
    planner, and it needs no checkpoint."""

    name = "const_vel"

    def __init__(self, *, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                 grid: GridSpec = GridSpec(), flow: str = "farneback", **kwargs):
        super().__init__(_ConstantVelocityFuture(tau_i, frame_dt_s, horizon_s, grid, flow), grid=grid, **kwargs)


class OracleDriver(ObserveNetDriver):
    """The temporal planner on ground-truth future grids from the scripted traffic."""

    name = "oracle"
    causal = False  # True: only the traffic in view now, at constant velocity (CausalOracleDriver)

    def __init__(self, *, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                 grid: GridSpec = GridSpec(), **kwargs):
        super().__init__(_GroundTruthFuture(tau_i, frame_dt_s, horizon_s, grid, causal=self.causal),
                         grid=grid, **kwargs)

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.module.scenario = scenario


class CausalOracleDriver(OracleDriver):
    """``oracle_cv``: the temporal planner on the traffic in view now (its true bodies, speeds
    and headings) carried on at constant velocity. What a driver that perceives perfectly but
    cannot know the traffic's intentions, or see beyond the grid, can do: where it collides
    and the oracle does not, the scenario asks for foresight no causal predictor has."""

    name = "oracle_cv"
    causal = True


__all__ = ["CausalOracleDriver", "ConstantVelocityDriver", "DWADriver", "DriverStats", "NextStateDriver",
           "ObserveNetDriver", "OracleDriver", "path_in_ego_frame"]
