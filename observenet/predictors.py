"""What the temporal planner plans on: a ``Predictor`` turns the driver's memory and route into
future grids, and future ego states when it has them.

  Predictor protocol    ``reset(scenario)``, ``predict(memory, route_xy_world) -> Prediction``,
                        and the facts the driver sizes its history and planner by: ``tau_i``
                        frames of history every ``frame_dt_s``, ``k`` frames predicted (from
                        ``t + frame_dt_s`` to ``t + k frame_dt_s = t + horizon_s``), the ``grid``
  NetworkPredictor      the trained ObserveNet (``ObserveNetModule.predict``)
  ConstantVelocity      every occupied cell of the newest grid moved on by its optical flow
  TrackedConstantVelocity  the occupied cells grouped into objects, tracked tick to tick by a
                        Kalman filter each, every moving object carried on at its velocity
                        (``perception.tracking``)
  Union                 the cell-wise maximum of two predictors' grids (the network's and the
                        constant-velocity prior's): the classic motion stays a floor under the
                        learned one; the states are the first predictor's
  GroundTruthFuture     the oracle: the scripted traffic's true future (``causal=False``), or
                        the traffic in view now carried on at constant velocity (``causal=True``,
                        the ``oracle_cv`` driver)

Grids are (K, H, W) float32 occupancy probabilities and states (K, 4) ``[x, y, v, phi]``, both
in the ego frame of the newest frame in memory.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from .perception import GridSpec, rasterise_footprints

if TYPE_CHECKING:
    from .memory import AugmentedMemory


class Prediction(NamedTuple):
    """One prediction: grids (K, H, W) float32, or None (a next-state-only network); states
    (K, 4) float32, or None (a predictor that predicts no ego states)."""

    grids: np.ndarray | None
    states: np.ndarray | None


@runtime_checkable
class Predictor(Protocol):
    """Memory and route in, a ``Prediction`` out."""

    name: str
    tau_i: int  # frames of history the prediction reads
    frame_dt_s: float  # seconds between frames, past and predicted
    k: int  # frames predicted
    grid: GridSpec  # of the frames read and predicted

    @property
    def horizon_s(self) -> float: ...

    def reset(self, scenario: Any) -> None:
        """Called once before each episode; privileged predictors (the oracles) read the scenario."""

    def predict(self, memory: AugmentedMemory, route_xy_world: np.ndarray) -> Prediction: ...


class _Frames:
    """The frame facts every predictor holds."""

    name = "predictor"

    def __init__(self, tau_i: int, frame_dt_s: float, k: int, grid: GridSpec):
        self.tau_i, self.frame_dt_s, self.k, self.grid = int(tau_i), float(frame_dt_s), int(k), grid

    @property
    def horizon_s(self) -> float:
        return self.k * self.frame_dt_s

    def reset(self, scenario: Any) -> None:
        pass


def frames_for(horizon_s: float, frame_dt_s: float) -> int:
    """The frames a weightless predictor predicts for ``horizon_s``."""
    return int(round(horizon_s / frame_dt_s))


class NetworkPredictor(_Frames):
    """The trained ObserveNet: ``module.predict(memory, route, precision=, prior_flow=, backend=)``.

    module: an ``ObserveNetModule`` (``ObserveNetModule.load(path)``), or any object with its
    ``predict``, ``hparams`` (``tau_i``, ``frame_dt_s``), ``k`` and ``grid``.
    precision: "32", or "bf16" (a bfloat16 autocast of the forward).
    prior_flow: None (the flow the model was trained with), or a flow of ``motion.FLOWS`` for
    its motion prior; prior_gap_s: None (the model's), or the prior's flow over this gap.
    backend: "torch", or "onnxruntime" (the same outputs to float32 rounding in about half the
    time; float32 only). Its export (seconds) happens here, not in the first tick's time.
    torch_threads: intra-op threads of the prediction, set before the export because the ONNX
    Runtime session takes torch's count (torch's setting is process-wide); one thread is the
    fastest for a single window, and parallel episodes run in separate processes. None: unchanged.
    """

    name = "observenet"

    def __init__(self, module, *, precision: str = "32", prior_flow: str | None = None,
                 prior_gap_s: float | None = None, backend: str = "torch", torch_threads: int | None = 1):
        hp = module.hparams
        super().__init__(int(hp.tau_i), float(hp.frame_dt_s), int(module.k), module.grid)
        if torch_threads:
            import torch
            torch.set_num_threads(int(torch_threads))
        self.module = module
        # passed only when set, so that stand-in modules with predict(memory, route, precision=) still work
        self.predict_kwargs: dict[str, str] = {"precision": precision}
        if prior_flow is not None:
            self.predict_kwargs["prior_flow"] = prior_flow
        if prior_gap_s is not None:
            self.predict_kwargs["prior_gap_s"] = prior_gap_s
        if backend != "torch":
            self.predict_kwargs["backend"] = backend
            if hasattr(module, "onnx_forward"):
                module.onnx_forward()

    def predict(self, memory, route_xy_world) -> Prediction:
        grids, states = self.module.predict(memory, route_xy_world, **self.predict_kwargs)
        return Prediction(grids, states)


class ConstantVelocity(_Frames):
    """The classic occupancy-forecasting baseline (the motion prior's and the prediction
    metrics' ``const_vel``, ``perception.motion.constant_velocity``): every occupied cell of the
    newest observed grid moved on by its optical flow between the two newest frames (with
    ``prior_gap_s``: from the lidar frame that long before the newest, as a model's prior of that
    gap). No states."""

    name = "const_vel"

    def __init__(self, *, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                 grid: GridSpec = GridSpec(), flow: str = "farneback", prior_gap_s: float | None = None):
        from .data.dataset import prior_gap_ticks
        from .perception.motion import FLOWS
        if flow not in FLOWS:
            raise ValueError(f"ConstantVelocity flow={flow!r}; choose from {', '.join(FLOWS)}")
        if prior_gap_s is not None:
            prior_gap_ticks(prior_gap_s, frame_dt_s)
        super().__init__(tau_i, frame_dt_s, frames_for(horizon_s, frame_dt_s), grid)
        self.flow = flow
        self.prior_gap_s = prior_gap_s  # the flow from the lidar frame this long before the newest (None: the previous frame)

    def predict(self, memory, route_xy_world) -> Prediction:
        from .memory import motion_prior
        grids = memory.frames_in(spec=self.grid)
        return Prediction(motion_prior(memory, grids, self.k, self.flow, self.prior_gap_s, self.grid)
                          .astype(np.float32), None)


class TrackedConstantVelocity(_Frames):
    """Constant velocity per tracked object (``perception.tracking``): the newest grid's cells
    that are not static (occupied in the previous frame, 0.5 s before) grouped into objects,
    each matched to a track at every tick and carried on at the track's
    filtered velocity, its body completed beyond the side the lidar sees. No states. The tracks
    are this predictor's state: ``reset`` clears them, and ``predict`` is called once per tick in
    time order (a call at the same time as the last reuses its tracks)."""

    name = "tracked_cv"

    def __init__(self, *, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                 grid: GridSpec = GridSpec(), config=None):
        from .perception.tracking import TrackerConfig
        super().__init__(tau_i, frame_dt_s, frames_for(horizon_s, frame_dt_s), grid)
        self.config = config or TrackerConfig()
        self.reset(None)

    def reset(self, scenario: Any) -> None:
        self.tracks: tuple = ()  # after the newest tick seen
        self.before: tuple = ()  # before it, so that a second call at that tick steps from the same tracks
        self.t_s = -np.inf

    def predict(self, memory, route_xy_world) -> Prediction:
        from .perception.tracking import extrapolate, find_objects, step_tracks
        grids, states, times = memory.frames()
        t, pose = float(times[-1]), np.asarray(states[-1], np.float64)[[0, 1, 3]]
        if t < self.t_s:
            raise ValueError(f"{self.name}: predict at t = {t} s after {self.t_s} s (reset() between episodes)")
        if t > self.t_s:
            self.before = self.tracks
        before = None
        if len(grids) > 1:  # the previous frame in the newest one's ego frame
            from .perception.warp import warp_grids
            before = warp_grids(grids[-2:-1], np.asarray(states[-2:-1], np.float64)[:, [0, 1, 3]], pose, self.grid)[0]
        objects = find_objects(grids[-1], self.grid, before)
        self.tracks, index = step_tracks(self.before, objects, pose, t, self.config)
        self.t_s = t
        ahead = self.frame_dt_s * np.arange(1, self.k + 1)
        return Prediction(extrapolate(objects, self.tracks, index, float(pose[2]), ahead, self.grid, self.config)
                          .astype(np.float32), None)


def _facts(p: Predictor) -> tuple:
    return p.tau_i, p.frame_dt_s, p.k, p.grid


class Union(_Frames):
    """The cell-wise maximum of ``first``'s and ``second``'s grids, on the same frames; the
    states are ``first``'s. With the network first and ``ConstantVelocity`` second, every cell
    that either occupies is occupied with the higher probability of the two, so that what the
    network forgets of a car the flow still carries (the earning-its-place issue's union lever)."""

    def __init__(self, first: Predictor, second: Predictor, *, name: str = "union"):
        a, b = _facts(first), _facts(second)
        if a != b:
            raise ValueError(f"Union: {first.name} and {second.name} must share tau_i, frame_dt_s, k and grid, "
                             f"got {a} and {b}")
        super().__init__(*a)
        self.first, self.second, self.name = first, second, name

    def reset(self, scenario: Any) -> None:
        self.first.reset(scenario)
        self.second.reset(scenario)

    def predict(self, memory, route_xy_world) -> Prediction:
        a = self.first.predict(memory, route_xy_world)
        b = self.second.predict(memory, route_xy_world)
        grids = b.grids if a.grids is None else a.grids if b.grids is None else np.maximum(a.grids, b.grids)
        return Prediction(grids, a.states)


class GroundTruthFuture(_Frames):
    """The oracle: future grids rendered from the traffic's scripted future (footprints at their
    planned positions), no states. ``causal=True`` (``oracle_cv``): only the agents whose body is
    on the grid now, each carried on at its current speed and heading: perfect perception, no
    knowledge of what the traffic will do or of what is out of view. Reads the scenario's
    traffic, given by ``reset(scenario)``."""

    def __init__(self, *, tau_i: int = 5, frame_dt_s: float = 0.5, horizon_s: float = 5.0,
                 grid: GridSpec = GridSpec(), causal: bool = False):
        super().__init__(tau_i, frame_dt_s, frames_for(horizon_s, frame_dt_s), grid)
        self.causal = causal
        self.name = "oracle_cv" if causal else "oracle"
        self.scenario = None

    def reset(self, scenario: Any) -> None:
        self.scenario = scenario

    def predict(self, memory, route_xy_world) -> Prediction:
        if self.scenario is None:
            raise RuntimeError(f"{self.name}: reset(scenario) first (the oracle reads the scenario's traffic)")
        _, states, times = memory.frames()
        t_now, pose = float(times[-1]), np.asarray(states[-1], np.float64)[[0, 1, 3]]
        ahead_s = self.frame_dt_s * np.arange(1, self.k + 1)
        taus = t_now + ahead_s
        if not self.causal:
            corners = scripted_footprints(self.scenario.traffic, t_now, taus)
            out = np.stack([rasterise_footprints(c, pose, self.grid) for c in corners]).astype(np.float32)
            return Prediction(out, None)
        corners = np.zeros((self.k, 0, 4, 2))  # (K, agents, 4, 2) world-frame footprints
        for agent in self.scenario.traffic:  # a handful of agents
            st = agent.vehicle.state()
            footprint = agent.vehicle.params.footprint
            if not rasterise_footprints(footprint(st.x_m, st.y_m, st.phi_rad)[None], pose, self.grid).any():
                continue  # out of view
            pts = np.array([st.x_m, st.y_m]) + np.outer(st.v_mps * ahead_s, [np.cos(st.phi_rad), np.sin(st.phi_rad)])
            fp = np.stack([footprint(x, y, st.phi_rad) for x, y in pts])
            corners = np.concatenate([corners, fp[:, None]], 1)
        out = np.stack([rasterise_footprints(c, pose, self.grid) for c in corners]).astype(np.float32)
        return Prediction(out, None)


def scripted_footprints(traffic, t_now_s: float, times_s: np.ndarray) -> np.ndarray:
    """(K, M, 4, 2) world-frame footprints of the M scripted ``traffic`` agents at the K
    ``times_s``: each where its script puts it, shifted along its route so that it starts from
    where it is at ``t_now_s`` (the oracle's ground truth, and World on Rails' logged future)."""
    times_s = np.asarray(times_s, np.float64)
    corners = np.zeros((len(times_s), 0, 4, 2))
    for agent in traffic:  # a handful of agents
        st = agent.vehicle.state()
        shift = agent.route.project(np.array([st.x_m, st.y_m])).s_m - float(agent.profile.distance(t_now_s))
        pts = agent.planned_xy(times_s, s0_m=shift)
        heads = agent.route.heading_at(shift + agent.profile.distance(times_s))
        fp = np.stack([agent.vehicle.params.footprint(x, y, float(h)) for (x, y), h in zip(pts, heads)])
        corners = np.concatenate([corners, fp[:, None]], 1)
    return corners


__all__ = ["ConstantVelocity", "GroundTruthFuture", "NetworkPredictor", "Prediction", "Predictor",
           "TrackedConstantVelocity", "Union",
           "frames_for", "scripted_footprints"]
