"""World on Rails' ego model: the kinematic bicycle of eq. 2 with a few fitted parameters.

World on Rails (Chen et al., ICCV 2021) assumes that the ego's actions do not change the world
and learns only the ego's own response to its actions: a kinematic bicycle whose parameters are
fitted to logged transitions by an L1 loss on a multi-step rollout. Here the bicycle is eq. 2 of
``observenet.dynamics`` (state ``z = [x, y, v, phi]`` of the rear axle: m, m, m/s, rad), written
in torch so that its parameters get gradients.

Action convention, the simulator's ``Command`` in normalised form: ``actions[..., 0]`` is the
steering command ``steer_cmd`` in [-1, 1] (the fraction of ``VehicleLimits.max_steer_rad``) and
``actions[..., 1]`` the target speed ``target_speed_mps`` (>= 0; 0 brakes to a stop). Both are
clipped to the car's command limits, as ``sim_pybullet.vehicle.Vehicle.clamp`` does.

Within one step of ``dt_s`` the model holds two inputs of eq. 2 constant:

    delta = steer_gain * max_steer_rad * steer_cmd                                 (rad)
    a     = clip((target_speed_mps - v) / (speed_lag_s + dt_s), -decel_mps2, accel_mps2)

The speed law is the simulator's: it ramps the target speed at the acceleration limits and
tracks it; ``speed_lag_s`` (>= 0) adds a first-order lag, and ``a * dt_s`` never overshoots the
target, so a target speed >= 0 never drives the car backwards. The yaw rate is eq. 2's with the
classic understeer gradient ``understeer_s2pm`` (>= 0; 0 is eq. 2):

    phi' = v tan(delta) / (wheelbase_m + understeer_s2pm * v^2)

so that the tyres' slip at speed, which the simulated car shows, can be fitted. The model is then
integrated by one RK4 step, as ``observenet.dynamics.ackermann_step`` integrates eq. 2. The
fitted parameters are ``EgoParams``; ``EgoParams.nominal`` gives eq. 2 with the car's nominal
``VehicleLimits``.
Not modelled: the steering-rate limit (the steering angle jumps to its command within a step;
the state has no steering angle, as the backup's grid has none). On the simulator's random-action
transitions it is the larger part of what the fit leaves (docs/wor.md).

This module fits and evaluates the model on transitions given as arrays; the random-action
transitions of the PyBullet world are ``observenet.wor.transitions``, and
``python -m observenet.wor.train stage=ego_model`` runs both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from types import MappingProxyType

import numpy as np
import torch
from torch import nn

from ..dynamics import VehicleLimits
from .config import PARAM_FLOORS, PARAM_NAMES, EgoFitConfig

_FLOOR = MappingProxyType(dict(zip(PARAM_NAMES, PARAM_FLOORS)))  # name -> floor, read-only


@dataclass(frozen=True)
class EgoParams:
    """The fitted parameters of ``EgoModel``.

    wheelbase_m: effective L of eq. 2; steer_gain: front-wheel angle per unit of steering command,
    in units of ``max_steer_rad``; accel_mps2 / decel_mps2: the largest speed-up / slow-down
    (both > 0); speed_lag_s: first-order lag of the speed toward its target (>= 0);
    understeer_s2pm: the understeer gradient (s^2/m, >= 0), the yaw rate's loss with speed.
    """

    wheelbase_m: float
    steer_gain: float
    accel_mps2: float
    decel_mps2: float
    speed_lag_s: float
    understeer_s2pm: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value >= _FLOOR[f.name]):
                raise ValueError(f"EgoParams.{f.name}={value!r}: must be finite and >= {_FLOOR[f.name]}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict, source: str = "EgoParams") -> EgoParams:
        """The parameters of a dict such as ``to_dict``'s (an ``ego_params.json``); a missing or
        unknown key raises ValueError naming it and ``source``."""
        missing, unknown = sorted(set(PARAM_NAMES) - set(d)), sorted(set(d) - set(PARAM_NAMES))
        if missing or unknown:
            raise ValueError(f"{source}: missing keys {missing}, unknown keys {unknown}; "
                             f"expected {', '.join(PARAM_NAMES)}")
        return EgoParams(**{k: float(d[k]) for k in PARAM_NAMES})

    @staticmethod
    def nominal(limits: VehicleLimits = VehicleLimits()) -> EgoParams:
        """Eq. 2 with the car's nominal parameters: its wheelbase, full steering at command 1,
        its acceleration limits, no lag."""
        return EgoParams(wheelbase_m=limits.wheelbase_m, steer_gain=1.0, accel_mps2=limits.max_accel_mps2,
                         decel_mps2=limits.max_decel_mps2, speed_lag_s=0.0, understeer_s2pm=0.0)


class EgoModel(nn.Module):
    """The kinematic bicycle of eq. 2 with learnable ``EgoParams`` (float64 scalars).

    ``forward(states, actions, dt_s)`` steps states (..., 4) ``[x, y, v, phi]`` under actions
    (..., 2) ``[steer_cmd, target_speed_mps]`` (broadcast against each other) by ``dt_s`` and
    returns (..., 4) in the states' dtype. The command limits (``max_steer_rad``, the speed range)
    are the car's ``VehicleLimits`` and are not fitted.
    """

    def __init__(self, params: EgoParams | None = None, limits: VehicleLimits = VehicleLimits()):
        super().__init__()
        self.limits = limits
        params = EgoParams.nominal(limits) if params is None else params
        for name in PARAM_NAMES:
            self.register_parameter(name, nn.Parameter(torch.tensor(float(getattr(params, name)),
                                                                    dtype=torch.float64)))

    def params(self) -> EgoParams:
        """The current parameter values (floored as ``forward`` uses them)."""
        return EgoParams(**{name: float(self._value(name).detach()) for name in PARAM_NAMES})

    def _value(self, name: str) -> torch.Tensor:
        return getattr(self, name).clamp(min=_FLOOR[name])

    def inputs(self, states: torch.Tensor, actions: torch.Tensor, dt_s: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 2's inputs held over the step: (accel_mps2, delta_rad), each broadcast to (...)."""
        lim = self.limits
        steer_cmd = actions[..., 0].clamp(-1.0, 1.0)
        target = actions[..., 1].clamp(lim.min_speed_mps, lim.max_speed_mps)
        delta = self._value("steer_gain") * lim.max_steer_rad * steer_cmd
        accel = (target - states[..., 2]) / (self._value("speed_lag_s") + float(dt_s))
        accel = torch.minimum(torch.maximum(accel, -self._value("decel_mps2")), self._value("accel_mps2"))
        return torch.broadcast_tensors(accel, delta)

    def _derivative(self, z: torch.Tensor, accel: torch.Tensor, tan_delta: torch.Tensor) -> torch.Tensor:
        v, phi = z[..., 2], z[..., 3]
        kappa = tan_delta / (self._value("wheelbase_m") + self._value("understeer_s2pm") * v * v)
        return torch.stack([v * torch.cos(phi), v * torch.sin(phi), accel, v * kappa], dim=-1)

    def forward(self, states: torch.Tensor, actions: torch.Tensor, dt_s: float) -> torch.Tensor:
        dtype = states.dtype
        accel, delta = self.inputs(states, actions, dt_s)
        accel = accel.to(dtype)
        tan_delta = torch.tan(delta).to(dtype)
        z = states.expand(accel.shape + (4,))
        h = float(dt_s)
        k1 = self._derivative(z, accel, tan_delta)  # RK4 as ackermann_step, inputs held over the step
        k2 = self._derivative(z + 0.5 * h * k1, accel, tan_delta)
        k3 = self._derivative(z + 0.5 * h * k2, accel, tan_delta)
        k4 = self._derivative(z + h * k3, accel, tan_delta)
        return z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def rollout(self, state0: torch.Tensor, actions: torch.Tensor, dt_s: float) -> torch.Tensor:
        """state0 (..., 4), actions (..., T, 2) -> (..., T + 1, 4), the start state first."""
        out = [state0]
        for k in range(actions.shape[-2]):  # the loop runs over time; the batch advances together
            out.append(self(out[-1], actions[..., k, :], dt_s))
        return torch.stack(out, dim=-2)


def _as_data(states, actions) -> tuple[torch.Tensor, torch.Tensor]:
    s = torch.as_tensor(np.asarray(states, dtype=np.float64))
    a = torch.as_tensor(np.asarray(actions, dtype=np.float64))
    if s.ndim != 3 or s.shape[-1] != 4 or s.shape[1] < 2:
        raise ValueError(f"states must have shape (N, T, 4) with T >= 2, got {tuple(s.shape)}")
    if a.shape != (s.shape[0], s.shape[1] - 1, 2):
        raise ValueError(f"actions must have shape (N, T - 1, 2) = {(s.shape[0], s.shape[1] - 1, 2)}, "
                         f"got {tuple(a.shape)}")
    if not (torch.isfinite(s).all() and torch.isfinite(a).all()):
        raise ValueError("states and actions must be finite")
    return s, a


def rollout_loss(pred: torch.Tensor, target: torch.Tensor, speed_weight: float = 0.0) -> torch.Tensor:
    """World on Rails' loss: L1 on position plus L1 on (cos, sin) of the heading, summed over the
    components and averaged over samples and steps; ``speed_weight`` adds L1 on the speed."""
    loss = (pred[..., :2] - target[..., :2]).abs().sum(-1)
    loss = loss + (torch.cos(pred[..., 3]) - torch.cos(target[..., 3])).abs()
    loss = loss + (torch.sin(pred[..., 3]) - torch.sin(target[..., 3])).abs()
    if speed_weight:
        loss = loss + float(speed_weight) * (pred[..., 2] - target[..., 2]).abs()
    return loss.mean()


@dataclass(frozen=True)
class RolloutError:
    """A model's open-loop rollout error against data, means over sequences and steps 1..T-1:
    position_m (Euclidean), heading_rad (absolute, wrapped), speed_mps (absolute), loss
    (``rollout_loss``, no speed term), final_position_m (the last step's position error)."""

    position_m: float
    heading_rad: float
    speed_mps: float
    loss: float
    final_position_m: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@torch.no_grad()
def rollout_error(model: EgoModel, states, actions, dt_s: float) -> RolloutError:
    """The model's open-loop rollout from each sequence's first state against the data.

    states (N, T, 4), actions (N, T - 1, 2) as in ``fit_ego_model``. Compare a fit with eq. 2 at
    the nominal parameters: ``rollout_error(EgoModel(), ...)``.
    """
    s, a = _as_data(states, actions)
    pred = model.rollout(s[:, 0], a, dt_s)[:, 1:]
    target = s[:, 1:]
    pos = torch.linalg.vector_norm(pred[..., :2] - target[..., :2], dim=-1)
    dphi = torch.remainder(pred[..., 3] - target[..., 3] + np.pi, 2 * np.pi) - np.pi
    return RolloutError(position_m=float(pos.mean()), heading_rad=float(dphi.abs().mean()),
                        speed_mps=float((pred[..., 2] - target[..., 2]).abs().mean()),
                        loss=float(rollout_loss(pred, target)), final_position_m=float(pos[:, -1].mean()))


@dataclass(frozen=True)
class FitReport:
    """What ``fit_ego_model`` did: the parameters and the rollout error on the fitted data
    before and after, and the training loss of each Adam step (steps,)."""

    params_initial: EgoParams
    params: EgoParams
    error_initial: RolloutError
    error_final: RolloutError
    losses: tuple[float, ...]


def fit_ego_model(states, actions, dt_s: float, config: EgoFitConfig = EgoFitConfig(), *,
                  init: EgoParams | None = None, limits: VehicleLimits = VehicleLimits(),
                  progress: bool = False) -> tuple[EgoModel, FitReport]:
    """Fit ``EgoParams`` to logged transitions by Adam on ``rollout_loss`` of full-length rollouts.

    states (N, T, 4) ``[x, y, v, phi]`` every ``dt_s``; actions (N, T - 1, 2)
    ``[steer_cmd, target_speed_mps]``, action k held from state k to state k + 1. Each Adam step
    rolls the model out from the first state of ``config.batch_size`` sequences (``EgoFitConfig``
    says the rest; its ``rollout_steps`` and ``holdout_fraction`` are the caller's, who cut the
    sequences). ``init`` (default ``EgoParams.nominal(limits)``) starts the fit. ``progress``: a
    progress bar over the steps.
    """
    from tqdm import tqdm

    s, a = _as_data(states, actions)
    cfg = config
    model = EgoModel(init, limits)
    for name in cfg.frozen:
        getattr(model, name).requires_grad_(False)
    trainable = [p for p in model.parameters() if p.requires_grad]
    error_initial = rollout_error(model, s, a, dt_s)
    params_initial = model.params()
    losses: list[float] = []
    if trainable:
        opt = torch.optim.Adam(trainable, lr=cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=0.05 * cfg.lr)
        gen = torch.Generator().manual_seed(cfg.seed)
        n = s.shape[0]
        for _ in tqdm(range(cfg.steps), desc="ego model fit", unit="step", disable=not progress):
            if cfg.batch_size is None or cfg.batch_size >= n:
                bs, ba = s, a
            else:
                idx = torch.randperm(n, generator=gen)[:cfg.batch_size]
                bs, ba = s[idx], a[idx]
            pred = model.rollout(bs[:, 0], ba, dt_s)
            loss = rollout_loss(pred[:, 1:], bs[:, 1:], cfg.speed_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
    report = FitReport(params_initial=params_initial, params=model.params(), error_initial=error_initial,
                       error_final=rollout_error(model, s, a, dt_s), losses=tuple(losses))
    return model, report


__all__ = ["EgoModel", "EgoParams", "FitReport", "PARAM_NAMES", "RolloutError", "fit_ego_model", "rollout_error",
           "rollout_loss"]
