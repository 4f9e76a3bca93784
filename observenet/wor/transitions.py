"""Random-action transitions of the ego in the PyBullet world: the data World on Rails fits its
ego model to.

The ego drives alone on the flat ground of an empty ``Layout`` (no roads, no scenery, so no
contact ever stops it), commanded as the closed loop commands it: ``Command(v_mps=target_speed_mps,
delta_rad=steer_cmd * max_steer_rad)`` each 0.1 s tick, through the simulator's acceleration and
steering-rate limits. ``TransitionSpec`` (``observenet.wor.config``) says how the actions are
drawn. The state ``[x, y, v, phi]`` of the rear axle is recorded every ``dt_s``; the heading is
unwrapped along each episode.

``collect`` caches the episodes under ``<cache_root()>/wor/transitions/<digest>/``, one
``episode_<e>.npz`` each, written atomically as it finishes: a killed collection resumes at the
first missing episode, and a changed spec, vehicle or ``FORMAT_VERSION`` gets a new digest.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .config import TransitionSpec

FORMAT_VERSION = 1  # bump when the recorded episodes change under an unchanged spec


@dataclass(frozen=True)
class Transitions:
    """Recorded episodes: states (E, N + 1, 4) ``[x, y, v, phi]`` every ``dt_s``, actions
    (E, N, 2) ``[steer_cmd, target_speed_mps]``, action k held from state k to state k + 1."""

    states: np.ndarray
    actions: np.ndarray
    dt_s: float

    def windows(self, steps: int, episodes=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """Every window of ``steps`` steps (stride 1) of the chosen episodes (an index or a slice
        of the episode axis): states (W, steps + 1, 4), actions (W, steps, 2)."""
        s, a = self.states[episodes], self.actions[episodes]
        if not 1 <= steps <= a.shape[1]:
            raise ValueError(f"rollout_steps={steps}: must lie in [1, {a.shape[1]}] (the steps of an episode)")
        sw = np.lib.stride_tricks.sliding_window_view(s, steps + 1, axis=1)  # (E, N + 1 - steps, 4, steps + 1)
        aw = np.lib.stride_tricks.sliding_window_view(a, steps, axis=1)[:, : sw.shape[1]]
        return (np.ascontiguousarray(sw.transpose(0, 1, 3, 2).reshape(-1, steps + 1, 4)),
                np.ascontiguousarray(aw.transpose(0, 1, 3, 2).reshape(-1, steps, 2)))


def spec_digest(spec: TransitionSpec) -> str:
    """12 hex digits of the spec, the vehicle's parameters and ``FORMAT_VERSION``."""
    from sim_pybullet.vehicle import VehicleParams

    blob = json.dumps({"format_version": FORMAT_VERSION, "spec": asdict(spec),
                       "vehicle": repr(VehicleParams())}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def default_dir(spec: TransitionSpec) -> Path:
    from ..data.generate import cache_root

    return cache_root() / "wor" / "transitions" / spec_digest(spec)


def drive_episode(spec: TransitionSpec, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode ``index`` of ``spec``: states (N + 1, 4) and actions (N, 2), N = steps_per_episode."""
    from sim_pybullet.layout import Layout
    from sim_pybullet.state import Command, EgoState
    from sim_pybullet.vehicle import VehicleParams
    from sim_pybullet.world import World

    rng = np.random.default_rng([spec.seed, index])
    params = VehicleParams()
    n = spec.steps_per_episode
    states, actions = np.empty((n + 1, 4)), np.empty((n, 2))
    with World(Layout()) as world:
        ticks = spec.dt_s / world.control_dt_s
        if abs(ticks - round(ticks)) > 1e-9 or round(ticks) < 1:
            raise ValueError(f"dt_s={spec.dt_s}: must be a whole number of control ticks of {world.control_dt_s} s")
        ego = world.add_vehicle(EgoState(0.0, 0.0, float(rng.uniform(0.0, spec.max_speed_mps)), 0.0), params, "ego")
        held = 0
        for k in range(n):  # the simulator steps in time; nothing to vectorise
            states[k] = ego.state().as_array()
            if held == 0:
                action = (rng.uniform(-1.0, 1.0), rng.uniform(0.0, spec.max_speed_mps))
                held = int(rng.integers(1, spec.max_hold_steps + 1))
            held -= 1
            actions[k] = action
            ego.set_command(Command(v_mps=float(action[1]), delta_rad=float(action[0]) * params.max_steer_rad))
            for _ in range(int(round(ticks))):
                world.step()
        states[n] = ego.state().as_array()
    states[:, 3] = np.unwrap(states[:, 3])
    return states, actions


def _episode_path(root: Path, index: int) -> Path:
    return root / f"episode_{index:05d}.npz"


def collect(spec: TransitionSpec, root: str | Path | None = None, *, progress: bool = True) -> Transitions:
    """The spec's episodes, driven now or read from ``root`` (default ``default_dir(spec)``)
    where an earlier run left them; each new episode is written there as it finishes."""
    from tqdm import tqdm

    root = Path(root) if root is not None else default_dir(spec)
    root.mkdir(parents=True, exist_ok=True)
    meta = {"spec": asdict(spec), "digest": spec_digest(spec), "format_version": FORMAT_VERSION}
    meta_path = root / "spec.json"
    if meta_path.exists() and json.loads(meta_path.read_text()) != meta:
        raise ValueError(f"{meta_path}: holds the transitions of another spec; use a fresh directory")
    meta_path.write_text(json.dumps(meta, indent=1))
    states, actions = [], []
    for e in tqdm(range(spec.episodes), desc="wor transitions", unit="episode", disable=not progress):
        path = _episode_path(root, e)
        if path.exists():
            with np.load(path) as f:
                s, a = f["states"], f["actions"]
        else:
            s, a = drive_episode(spec, e)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, states=s, actions=a)
            os.replace(tmp, path)
        states.append(s)
        actions.append(a)
    return Transitions(np.stack(states), np.stack(actions), spec.dt_s)


__all__ = ["FORMAT_VERSION", "Transitions", "collect", "default_dir", "drive_episode", "spec_digest"]
