"""The closed-loop drivers: the DWA baseline, the temporal planner on a predictor, and the
next-state ablation.

Each implements ``sim_pybullet.runner.Driver`` (``reset(scenario)``, ``act(observation) ->
Command``) and shares one front end and one back end:

  perception  lidar scan -> ``Perception.occupancy`` -> (H, W) grid in the ego frame (the same
              call that dataset generation records, so the network sees what it was trained on)
  path        the reference route around the ego, in the ego frame
  NMPC        ``observenet.control.NMPC`` tracks the plan, in the world frame so that its warm
              start (the previous solution shifted by a tick) stays valid from tick to tick

and in between:

  DWADriver        DWA on the current grid (the paper's baseline)
  TemporalDriver   Augmented Memory -> a ``Predictor`` (``observenet.predictors``) -> EKF over
                   the predicted states, when there are any and ``kalman`` -> temporal planner
                   over past and predicted grids -> TOPP-RA profile. The trained network gives
                   ObserveNet Control (``kalman=False``: the ``no_kalman`` ablation), the
                   constant-velocity predictor the ``const_vel`` baseline, the ground truth the
                   oracles (an upper bound no paper anchor reports)
  NextStateDriver  the ``next_state_only`` ablation: the network's predicted next state is the
                   NMPC's reference (no temporal planner, no EKF)

The drivers by name, with what each needs, are ``observenet.registry``; the builders below
(``observenet_driver``, ``const_vel_driver``, ``oracle_driver``) assemble the predictor and the
driver for callers that name one directly.

The predictors' frames are every ``frame_dt_s``, the newest being the current tick (that is how
the dataset's windows are anchored): a predicting driver keeps the last ``(tau_i - 1) * stride +
1`` ticks and refills the ``AugmentedMemory`` with every ``stride``-th of them each tick. Until
the history is full (the first ``(tau_i - 1) * frame_dt_s``) it plans with plain DWA.

Per-stage wall times (ms) of every tick are kept in ``stats.stage_ms``; NMPC and profile
fallbacks and planner fallbacks are counted in ``stats.counters``.

``act_with_diagnostics(obs) -> (Command, TickDiagnostics)`` returns what a video of the tick
needs (``observenet.eval.video``) with the command, as references to what the tick computed
anyway (no copies); ``act`` is the same tick without them.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sim_pybullet.lidar import LidarConfig
from sim_pybullet.state import Command

from .control import NMPC, NMPCConfig
from .data.dataset import to_frame
from .malloc import keep_freed_memory as _keep_freed_memory
from .dynamics import VehicleLimits
from .memory import AugmentedMemory
from .perception import GridSpec, Perception, PerceptionConfig, sensor_to_ego, world_to_ego
from .perception.grid import ego_to_world
from .planning import DWAConfig, DWAPlanner, EKFConfig, AckermannEKF, ReferencePath, TemporalConfig, TemporalPlanner, Trajectory
from .planning import overtake
from .predictors import (ConstantVelocity, GroundTruthFuture, NetworkPredictor, Prediction, Predictor,
                         TrackedConstantVelocity, Union)

if TYPE_CHECKING:
    from .planning.profile import ProfileConfig

PATH_BEHIND_M = 10.0  # reference path kept behind the ego
PATH_AHEAD_M = 80.0  # and ahead of it: beyond the DWA's 30 m look-ahead and the grid's 51 m


@dataclass
class DriverStats:
    """What a driver measured over an episode."""

    stage_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    counters: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    # one value per tick of the episode (the pass decision's phase and view), for the series npz
    ticks: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))

    def reset(self) -> None:
        self.stage_ms.clear()
        self.counters.clear()
        self.ticks.clear()

    def tick_series(self) -> dict[str, np.ndarray]:
        """The per-tick values as arrays, each (T,)."""
        return {k: np.asarray(v) for k, v in self.ticks.items()}

    def summary(self) -> dict[str, float]:
        out = {f"{k}_ms_median": float(np.median(v)) for k, v in self.stage_ms.items() if v}
        out.update({f"{k}_ms_p95": float(np.percentile(v, 95)) for k, v in self.stage_ms.items() if v})
        out.update({k: int(v) for k, v in self.counters.items()})
        return out


@dataclass(frozen=True)
class TickDiagnostics:
    """What one tick saw and planned, all in its ego frame.

    grid: (H, W) the current occupancy; path: (M, 2) the reference path; candidates: (S, T+1, 4)
    the candidate states of the DWA call that produced the plan (the temporal planner's first
    step), None when no DWA ran; plan: the trajectory the NMPC tracked; prediction: the
    predictor's output, None on ticks that did not predict; phase: ``dwa`` (the baseline),
    ``warmup`` (history not full yet: plain DWA), ``temporal`` or ``next_state`` (planned on a
    prediction). pass_phase: the pass decision's phase (``planning.overtake.PHASES``; "" when
    the driver has none); pass_view: what it saw this tick (None on warm-up ticks).
    """

    grid: np.ndarray | None = None
    path: np.ndarray | None = None
    candidates: np.ndarray | None = None
    plan: Trajectory | None = None
    prediction: Prediction | None = None
    phase: str = ""
    pass_phase: str = ""
    pass_view: overtake.LaneView | None = None


# the pass decision's per-tick series (DriverStats.ticks): the phase as its index in PHASES, and
# the view's distances and the leader's speed (nan when not seen)
PASS_SERIES = ("pass_phase", "pass_free_ahead_m", "pass_blocked_ahead_m", "pass_leader_gap_m",
               "pass_leader_speed_mps")


def _nan_if_none(x) -> float:
    return float("nan") if x is None else float(x)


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
    """Front end (perception, path) and back end (NMPC) shared by every driver; a driver
    implements ``_tick(obs) -> (Command, TickDiagnostics)``."""

    needs_lidar = True
    # The paper's drivers sense range only: the runner leaves ``Observation.signal`` (the town's
    # lights and stop signs) None for them, so ObserveNet Control and DWA never see a signal.
    reads_signals = False

    def __init__(self, name: str, *, grid: GridSpec = GridSpec(), perception: PerceptionConfig = PerceptionConfig(),
                 dwa: DWAConfig = DWAConfig(), nmpc: NMPCConfig = NMPCConfig(),
                 limits: VehicleLimits = VehicleLimits()):
        self.name = name
        self.grid = grid
        self.perception = Perception(grid, perception)
        self.limits = limits
        self.dwa = DWAPlanner(dwa, limits, grid)
        self.nmpc = NMPC(nmpc, limits)
        self.stats = DriverStats()

    def reset(self, scenario) -> None:
        self.nmpc.reset()
        self.stats.reset()

    def act(self, obs) -> Command:
        return self.act_with_diagnostics(obs)[0]

    def act_with_diagnostics(self, obs) -> tuple[Command, TickDiagnostics]:
        t0 = time.perf_counter()
        out = self._tick(obs)
        self.stats.stage_ms["tick"].append((time.perf_counter() - t0) * 1e3)
        diag = out[1]
        if diag.pass_phase:
            v = diag.pass_view
            seen = ((float("nan"),) * 4 if v is None else
                    (v.free_ahead_m, v.blocked_ahead_m, _nan_if_none(v.leader_gap_m), _nan_if_none(v.leader_speed_mps)))
            for key, value in zip(PASS_SERIES, (overtake.PHASES.index(diag.pass_phase),) + seen):
                self.stats.ticks[key].append(value)
        return out

    def _tick(self, obs) -> tuple[Command, TickDiagnostics]:
        raise NotImplementedError

    def perceive(self, obs) -> np.ndarray:
        with _Timer(self.stats, "perception"):
            scan = obs.scan
            return self.perception.occupancy(sensor_to_ego(scan.points, scan.mount_xyz))

    def track(self, obs, plan: Trajectory) -> Command:
        """NMPC on ``plan`` (ego frame of this tick), solved in the world frame."""
        with _Timer(self.stats, "nmpc"):
            result = self.nmpc.control(obs.ego, plan.to_world(ego_pose(obs.ego)), obs.steering_rad)
        if result.fallback is not None:
            self.stats.counters[f"nmpc_fallback_{result.fallback}"] += 1
            self.stats.counters["nmpc_fallbacks"] += 1
        return result.command

    def plain_dwa(self, obs, grid: np.ndarray, path: np.ndarray,
                  left_kerb_m: float | None = None) -> tuple[Trajectory, np.ndarray]:
        """DWA on ``grid`` (``left_kerb_m``: ``DWAPlanner.plan``'s): (the chosen trajectory, the
        (S, T+1, 4) candidates)."""
        with _Timer(self.stats, "dwa"):
            res = self.dwa.plan(obs.ego.v_mps, grid, path, delta_rad=obs.steering_rad,
                                target_speed_mps=obs.ref_speed_mps, left_kerb_m=left_kerb_m)
        if res.fallback:
            self.stats.counters["planner_fallbacks"] += 1
        return res.trajectory, res.candidates


class DWADriver(_ClosedLoopDriver):
    """The baseline: DWA on the current grid, then the NMPC."""

    def __init__(self, *, name: str = "dwa", **kwargs):
        super().__init__(name, **kwargs)

    def _tick(self, obs) -> tuple[Command, TickDiagnostics]:
        grid = self.perceive(obs)
        path = path_in_ego_frame(obs.route, obs.ego)
        plan, candidates = self.plain_dwa(obs, grid, path)
        return self.track(obs, plan), TickDiagnostics(grid, path, candidates, plan, None, "dwa")


@dataclass(frozen=True)
class _WorldPlan:
    """A tick's z_d in the world: times ``t_s`` (N,) absolute, positions ``xy`` (N, 2)."""

    t_s: np.ndarray
    xy: np.ndarray

    @staticmethod
    def of(plan: Trajectory, t_s: float, pose) -> "_WorldPlan":
        return _WorldPlan(t_s + np.asarray(plan.t_s, np.float64), ego_to_world(plan.states[:, :2], pose))

    def at(self, times_s: np.ndarray, pose) -> np.ndarray:
        """(len(times_s), 2) the plan's positions at ``times_s`` in the ego frame at ``pose``,
        linearly interpolated; NaN outside its span."""
        x = np.interp(times_s, self.t_s, self.xy[:, 0], left=np.nan, right=np.nan)
        y = np.interp(times_s, self.t_s, self.xy[:, 1], left=np.nan, right=np.nan)
        return world_to_ego(np.stack([x, y], -1), pose)


class _History:
    """The last ``(tau_i - 1) * stride + 1`` ticks; ``push`` refills an AugmentedMemory with
    all of them, oldest first, so that it keeps every ``stride``-th as a frame (the newest being
    the current tick) and the ticks before the newest frame for a short-gap motion prior
    (``AugmentedMemory.recent_in``)."""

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
        for t, g, s in self.ticks:
            self.memory_.push(t, g, s)
        return self.memory_


class _PredictingDriver(_ClosedLoopDriver):
    """Perception -> history -> ``predictor.predict`` -> ``_plan`` -> NMPC, with plain DWA
    until the history holds ``tau_i`` frames. The grid is the predictor's.

    keep_freed_memory: glibc's malloc keeps each tick's freed temporaries mapped for the next
    tick instead of faulting in fresh pages every tick (``observenet.malloc``; process-wide;
    where the heap's layout made a process fault, a 10-12 ms forward became 8.5-9 ms).
    """

    phase: str  # of the ticks planned on a prediction (TickDiagnostics.phase)

    def __init__(self, predictor: Predictor, *, name: str | None = None, keep_freed_memory: bool = True,
                 **kwargs):
        super().__init__(name or predictor.name, grid=predictor.grid, **kwargs)
        if keep_freed_memory:
            _keep_freed_memory()
        self.predictor = predictor
        self.history = _History(predictor.tau_i, predictor.frame_dt_s)

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.history.reset()
        self.predictor.reset(scenario)

    def _tick(self, obs) -> tuple[Command, TickDiagnostics]:
        grid = self.perceive(obs)
        ego = obs.ego
        path = path_in_ego_frame(obs.route, ego)
        memory = self.history.push(obs.t_s, grid, np.array([ego.x_m, ego.y_m, ego.v_mps, ego.phi_rad]))
        if memory is None:  # history not full yet: plain DWA
            self.stats.counters["warmup_ticks"] += 1
            plan, candidates = self.plain_dwa(obs, grid, path, self._warmup_left_kerb_m())
            return self.track(obs, plan), TickDiagnostics(grid, path, candidates, plan, None, "warmup",
                                                          pass_phase=self._idle_pass_phase())
        with _Timer(self.stats, "predict"):
            prediction = self.predictor.predict(memory, obs.route.points)
        plan, candidates, pass_phase, pass_view = self._plan(obs, memory, path, prediction)
        return self.track(obs, plan), TickDiagnostics(grid, path, candidates, plan, prediction, self.phase,
                                                      pass_phase, pass_view)

    def _idle_pass_phase(self) -> str:
        """The pass phase of a warm-up tick ("" for a driver without the pass decision)."""
        return ""

    def _left_kerb_m(self) -> float | None:
        """The pass decision's left kerb for this tick (``overtake.left_kerb_m``); None without one."""
        return None

    def _warmup_left_kerb_m(self) -> float | None:
        """The left kerb of a warm-up tick: the pass decision's (``_left_kerb_m``)."""
        return self._left_kerb_m()

    def _plan(self, obs, memory: AugmentedMemory, path: np.ndarray, prediction: Prediction
              ) -> tuple[Trajectory, np.ndarray | None, str, overtake.LaneView | None]:
        """(the plan for the NMPC, the candidates of the DWA call that made it or None, the pass
        phase or "", the pass decision's view or None)."""
        raise NotImplementedError


class TemporalDriver(_PredictingDriver):
    """The temporal planner on ``predictor``'s grids: memory -> prediction -> EKF -> temporal
    planner -> profile -> NMPC.

    predictor: a ``Predictor`` (``observenet.predictors``); its grid, history and frame spacing
    set the driver's.
    kalman: smooth the predicted states, when the predictor gives any, with the EKF; False is
    the ``no_kalman`` ablation.
    temporal, ekf, profile: the temporal planner's, the EKF's and the speed profile's settings.
    With ``temporal.overtake.enabled`` the pass decision (``planning.overtake``) picks the
    reference each tick (the route, or the passing lane) and, after an abort, the target speed;
    its passes are counted in ``stats.counters`` (``passes_completed``, ``passes_aborted``).
    """

    phase = "temporal"

    def __init__(self, predictor: Predictor, *, name: str | None = None, kalman: bool = True,
                 temporal: TemporalConfig = TemporalConfig(), ekf: EKFConfig = EKFConfig(),
                 profile: ProfileConfig | None = None, **kwargs):
        super().__init__(predictor, name=name, **kwargs)
        from .planning import SpeedProfiler  # toppra: imported only by the drivers that profile

        self.kalman = kalman
        self.temporal = TemporalPlanner(temporal, self.dwa)
        self.ekf = AckermannEKF(ekf, self.limits)
        self.profiler = SpeedProfiler(profile, self.limits)
        self.pass_state = overtake.PassState()
        self.previous_plan: _WorldPlan | None = None  # the last tick's z_d, for consistency_weight_per_m
        self.previous_offset_m = 0.0  # the last tick's path shift, for the wide-gap rule

    def reset(self, scenario) -> None:
        super().reset(scenario)
        self.pass_state = overtake.PassState()
        self.previous_plan = None
        self.previous_offset_m = 0.0

    def _idle_pass_phase(self) -> str:
        return self.pass_state.phase if self.temporal.config.overtake.enabled else ""

    def _left_kerb_m(self) -> float | None:
        cfg = self.temporal.config.overtake
        return overtake.left_kerb_m(self.pass_state, cfg) if cfg.enabled else None

    def _warmup_left_kerb_m(self) -> float | None:
        """The nearer of the pass decision's kerb and ``TemporalConfig.warmup_left_kerb_m``."""
        kerbs = [k for k in (self._left_kerb_m(), self.temporal.config.warmup_left_kerb_m) if k is not None]
        return min(kerbs) if kerbs else None

    def _decide_pass(self, obs, path: np.ndarray, past_grids: np.ndarray, past_times_s: np.ndarray,
                     pred_grids) -> tuple[ReferencePath | np.ndarray, float, overtake.LaneView]:
        """The pass decision's tick: (the reference to plan on, the target speed, its view)."""
        cfg = self.temporal.config
        ego = obs.ego
        ego_s = obs.route.project(np.array([ego.x_m, ego.y_m])).s_m
        ref = ReferencePath(path, self.dwa.config.path_spacing_m)
        with _Timer(self.stats, "overtake"):
            pred = np.zeros((0,) + self.grid.shape, np.float32) if pred_grids is None else pred_grids
            view = overtake.lane_view(
                ref, past_grids, past_times_s, pred, (np.arange(len(pred)) + 1) * self.predictor.frame_dt_s,
                spec=self.grid, limits=self.limits, config=cfg.overtake,
                seen=self._scan_coverage(obs.scan), ego_s_m=ego_s, ego_speed_mps=ego.v_mps,
                route_left_m=obs.route.length_m - ego_s,
                occupied_threshold=self.dwa.config.occupied_threshold,
                predicted_threshold=cfg.predicted_occupied_threshold,
                reach_speed_mps=cfg.reach_speed_mps if cfg.overtake.reach_gate else None,
                reach_margin_m=cfg.reach_margin_m)
            before = self.pass_state
            state = overtake.decide(before, view, obs.t_s, obs.ref_speed_mps, self.limits, cfg.overtake)
        self.pass_state = state
        self.stats.counters["passes_completed"] += state.completed - before.completed
        self.stats.counters["passes_aborted"] += state.aborted - before.aborted
        offset = overtake.path_offset_m(state, cfg.overtake)
        speed = overtake.target_speed_mps(state, view, obs.t_s, obs.ref_speed_mps, self.limits, cfg.overtake)
        return (ref.offset(offset) if offset else ref), speed, view

    def _scan_coverage(self, scan):
        """points (N, 2) -> (N,) whether ``scan`` would have shown a car there
        (``overtake.seen_points``, the default lidar's channel elevations); None without a scan."""
        if scan is None:
            return None
        elevation = LidarConfig(channels=scan.ranges_m.shape[0]).elevation_rad()
        pc = self.perception.config
        return lambda xy: overtake.seen_points(xy, scan.ranges_m, elevation, scan.mount_xyz,
                                               band_m=(pc.min_height_m, pc.max_height_m),
                                               max_distance_m=pc.max_distance_m, fov_half_deg=pc.fov_half_deg,
                                               tolerance_m=self.grid.resolution_m)

    def _plan(self, obs, memory, path, prediction):
        ego = obs.ego
        frame_dt_s = self.predictor.frame_dt_s
        pred_grids, pred_states = prediction
        start = np.array([0.0, 0.0, ego.v_mps, 0.0])
        if pred_states is not None and self.kalman:
            with _Timer(self.stats, "ekf"):
                pred_states = self.ekf.smooth(pred_states, frame_dt_s, start, obs.steering_rad)
        _, states_w, times = memory.frames()
        past_grids = memory.frames_in(spec=self.grid)
        past_states = to_frame(np.asarray(states_w, np.float64), ego_pose(ego))
        reference, target_speed, view = path, obs.ref_speed_mps, None
        if self.temporal.config.overtake.enabled:
            reference, target_speed, view = self._decide_pass(obs, path, past_grids, times - obs.t_s, pred_grids)
        consistent = self.temporal.config.consistency_weight_per_m > 0
        previous = None
        n_pred = 0 if pred_grids is None else len(pred_grids)
        if consistent and self.previous_plan is not None and n_pred:
            previous = self.previous_plan.at(obs.t_s + (np.arange(n_pred) + 1) * frame_dt_s, ego_pose(ego))
        with _Timer(self.stats, "temporal"):
            res = self.temporal.plan(pred_grids, reference, frame_dt_s, state=start, delta_rad=obs.steering_rad,
                                     past_grids=past_grids, past_states=past_states,
                                     past_times_s=times - obs.t_s, predicted_states=pred_states,
                                     previous_xy=previous,
                                     target_speed_mps=target_speed, left_kerb_m=self._left_kerb_m(),
                                     previous_offset_m=self.previous_offset_m)
        self.previous_offset_m = res.path_offset_m
        if consistent:  # kept only where the next tick reads it
            self.previous_plan = _WorldPlan.of(res.desired, obs.t_s, ego_pose(ego))
        self.stats.counters["planner_fallbacks"] += int(res.n_fallback)
        candidates = res.steps[0].candidates if res.steps else None
        desired = res.desired
        with _Timer(self.stats, "profile"):
            prof = self.profiler.profile(desired.states[:, :2], ego.v_mps, v_cap_mps=desired.states[:, 2])
        if prof.fallback:
            self.stats.counters["profile_fallbacks"] += 1
        plan = prof.to_trajectory() if prof.t_s[-1] > 0 else desired
        return plan, candidates, (self.pass_state.phase if view is not None else ""), view


class NextStateDriver(_PredictingDriver):
    """The ``next_state_only`` ablation: the predicted state at ``t + frame_dt_s`` is the NMPC
    reference, straight from the predictor (a network trained with ``next_state_only``)."""

    phase = "next_state"

    def __init__(self, predictor: Predictor, *, name: str = "next_state_only", **kwargs):
        super().__init__(predictor, name=name, **kwargs)

    def _plan(self, obs, memory, path, prediction):
        if prediction.states is None:
            raise ValueError(f"{self.name}: the predictor {self.predictor.name!r} predicts no states to track")
        nxt = np.asarray(prediction.states[0], np.float64)
        plan = Trajectory(t_s=np.array([0.0, self.predictor.frame_dt_s]),
                          states=np.stack([np.array([0.0, 0.0, obs.ego.v_mps, 0.0]), nxt]))
        return plan, None, "", None


# -- builders: a predictor and its driver -----------------------------------------------------------

def observenet_driver(module, *, kalman: bool = True, next_state_only: bool = False, name: str | None = None,
                      predict_precision: str = "32", predict_prior_flow: str | None = None,
                      predict_prior_gap_s: float | None = None,
                      predict_backend: str = "torch", torch_threads: int | None = 1,
                      **kwargs) -> TemporalDriver | NextStateDriver:
    """ObserveNet Control on a trained ``ObserveNetModule`` (``ObserveNetModule.load(path)``):
    ``TemporalDriver`` on its ``NetworkPredictor`` (``kalman=False``: ``no_kalman``), or with
    ``next_state_only`` the ``NextStateDriver``. The ``predict_*`` and ``torch_threads``
    arguments are ``NetworkPredictor``'s; the rest go to the driver."""
    predictor = NetworkPredictor(module, precision=predict_precision, prior_flow=predict_prior_flow,
                                 prior_gap_s=predict_prior_gap_s, backend=predict_backend, torch_threads=torch_threads)
    if next_state_only:
        return NextStateDriver(predictor, name=name or "next_state_only", **kwargs)
    return TemporalDriver(predictor, name=name or ("observenet" if kalman else "no_kalman"), kalman=kalman, **kwargs)


def union_driver(module, *, flow: str | None = None, tracked: bool = False, predict_precision: str = "32",
                 predict_prior_flow: str | None = None, predict_prior_gap_s: float | None = None,
                 predict_backend: str = "torch", torch_threads: int | None = 1, name: str = "observenet_union",
                 **kwargs) -> TemporalDriver:
    """ObserveNet Control on ``Union(NetworkPredictor(module), ConstantVelocity(...))``: the
    network's grids with the constant-velocity prior's as a floor (cell-wise maximum), on the
    network's history, frames and grid, EKF on the network's states. ``flow``: the prior's
    optical flow (None: the one the network was trained with). ``tracked``: the floor is
    ``TrackedConstantVelocity`` instead (the grid's objects tracked at the tick)."""
    net = NetworkPredictor(module, precision=predict_precision, prior_flow=predict_prior_flow,
                           prior_gap_s=predict_prior_gap_s, backend=predict_backend, torch_threads=torch_threads)
    if tracked:
        floor = TrackedConstantVelocity(tau_i=net.tau_i, frame_dt_s=net.frame_dt_s, horizon_s=net.horizon_s,
                                        grid=net.grid)
        return TemporalDriver(Union(net, floor, name=name), name=name, kalman=True, **kwargs)
    if flow is None:
        flow = predict_prior_flow or (str(module.net_config.prior_flow) if hasattr(module, "net_config")
                                      else "farneback")
    prior = ConstantVelocity(tau_i=net.tau_i, frame_dt_s=net.frame_dt_s, horizon_s=net.horizon_s, grid=net.grid,
                             flow=flow, prior_gap_s=predict_prior_gap_s or getattr(getattr(module, "net_config", None),
                                                                                   "prior_gap_s", None))
    return TemporalDriver(Union(net, prior, name=name), name=name, kalman=True, **kwargs)


def const_vel_driver(*, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                     grid: GridSpec = GridSpec(), flow: str = "farneback", prior_gap_s: float | None = None,
                     **kwargs) -> TemporalDriver:
    """The temporal planner on constant-velocity predictions: ObserveNet Control with the
    network replaced by the classic occupancy-forecasting baseline (no predicted states, so no
    EKF and no state prior). Between DWA (no prediction) and the oracle (the true future), it
    shows how much of ObserveNet Control's result comes from the learned prediction and how much
    from the planner, and it needs no checkpoint."""
    predictor = ConstantVelocity(tau_i=tau_i, frame_dt_s=frame_dt_s, horizon_s=horizon_s, grid=grid, flow=flow,
                                 prior_gap_s=prior_gap_s)
    return TemporalDriver(predictor, **kwargs)


def tracked_cv_driver(*, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                      grid: GridSpec = GridSpec(), **kwargs) -> TemporalDriver:
    """The temporal planner on ``TrackedConstantVelocity``: the lidar grid's objects tracked at
    the tick and carried on at constant velocity. Between ``const_vel`` (the flow of cells) and
    ``oracle_cv`` (the true bodies in view, carried on at constant velocity)."""
    predictor = TrackedConstantVelocity(tau_i=tau_i, frame_dt_s=frame_dt_s, horizon_s=horizon_s, grid=grid)
    return TemporalDriver(predictor, **kwargs)


def oracle_driver(*, causal: bool = False, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                  grid: GridSpec = GridSpec(), **kwargs) -> TemporalDriver:
    """The temporal planner on ground-truth future grids from the scripted traffic (``oracle``).
    ``causal=True`` (``oracle_cv``): on the traffic in view now (its true bodies, speeds and
    headings) carried on at constant velocity, what a driver that perceives perfectly but cannot
    know the traffic's intentions, or see beyond the grid, can do: where it collides and the
    oracle does not, the scenario asks for foresight no causal predictor has."""
    predictor = GroundTruthFuture(tau_i=tau_i, frame_dt_s=frame_dt_s, horizon_s=horizon_s, grid=grid, causal=causal)
    return TemporalDriver(predictor, **kwargs)


class DriverWrapper:
    """A ``Driver`` around another that drives exactly as it does: the name, the lidar need,
    ``reset`` and every other attribute (``stats``, ``limits``, ``grid``, ...) are the wrapped
    driver's. A subclass overrides ``act_with_diagnostics`` to look at each tick (the video
    films it, the trace keeps its predictions)."""

    def __init__(self, driver):
        self.driver = driver

    @property
    def name(self) -> str:
        return self.driver.name

    @property
    def needs_lidar(self) -> bool:
        return self.driver.needs_lidar

    def reset(self, scenario) -> None:
        self.driver.reset(scenario)

    def act(self, obs) -> Command:
        return self.act_with_diagnostics(obs)[0]

    def act_with_diagnostics(self, obs) -> tuple[Command, TickDiagnostics]:
        act = getattr(self.driver, "act_with_diagnostics", None)
        return act(obs) if act is not None else (self.driver.act(obs), TickDiagnostics())

    def __getattr__(self, name):
        d = self.__dict__.get("driver")
        if d is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(d, name)


# the names ``observenet.bench`` and the README call the builders by
ObserveNetDriver = observenet_driver
OracleDriver = oracle_driver

__all__ = ["DWADriver", "DriverStats", "DriverWrapper", "NextStateDriver", "ObserveNetDriver", "OracleDriver", "TemporalDriver",
           "TickDiagnostics", "const_vel_driver", "observenet_driver", "oracle_driver", "path_in_ego_frame",
           "tracked_cv_driver", "union_driver"]
