"""What a driver predicted before its episode went wrong: the predictions made 1, 2 and 3 s
before an event, for the moment of the event, beside where the cars really were.

``python -m observenet.eval.trace --scenario rear_passby --seed 0 --driver observenet`` replays
one episode as the closed-loop evaluation runs it (same lidar noise, same driver settings;
``--pass`` turns the pass decision on) and writes ``trace_<scenario>_<driver>_seed<NNN>.png`` and
its ``.json`` to ``--out``.

The event is the first contact in a collided episode; otherwise the start of the first
standstill (below 0.2 m/s for 3 s) after the first 2 s, the freezing of the earning-its-place
issue; otherwise the episode's end. For each lead L, the panel shows the prediction the driver
made at ``t_event - L`` for the frame L ahead (its step ``L / frame_dt_s``), in the ego frame of
that tick, with the ego's and the other cars' true bodies at ``t_event`` drawn on it. The JSON
gives, per lead, the highest predicted probability inside each true body (did the prediction
put the colliding car, or the ego's own future place, where it was).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..drivers import DriverWrapper
from ..perception import GridSpec, rasterise_footprints
from .closed_loop import _episode_seed_rng, make_driver

STANDSTILL_MPS = 0.2
STANDSTILL_S = 3.0


class _Recorder(DriverWrapper):
    """The wrapped driver, driving unchanged; each tick's prediction (float16) and pose kept by time."""

    def __init__(self, driver):
        super().__init__(driver)
        self.predictions: dict[float, np.ndarray] = {}
        self.poses: dict[float, np.ndarray] = {}

    def act_with_diagnostics(self, obs):
        command, diag = super().act_with_diagnostics(obs)
        t = round(float(obs.t_s), 3)
        if diag.prediction is not None and diag.prediction.grids is not None:
            self.predictions[t] = diag.prediction.grids.astype(np.float16)
        self.poses[t] = np.array([obs.ego.x_m, obs.ego.y_m, obs.ego.phi_rad])
        return command, diag


def event_time(t_s: np.ndarray, speed_mps: np.ndarray, contacts) -> tuple[float, str]:
    """(time, kind) of the episode's event: the first contact, the first standstill after 2 s,
    or the end."""
    if contacts:
        return float(contacts[0].t_s), "collision"
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 0.1
    need = int(round(STANDSTILL_S / dt))
    still = (speed_mps < STANDSTILL_MPS) & (t_s >= 2.0)
    run = 0
    for i, s in enumerate(still):  # one pass over the ticks
        run = run + 1 if s else 0
        if run >= need:
            return float(t_s[i - need + 1]), "standstill"
    return float(t_s[-1]), "end"


def _bodies(log, i: int) -> list[tuple[str, np.ndarray]]:
    """The true (4, 2) world footprints at tick ``i``: the ego's, then each agent's (every car
    of the scenarios has the default body)."""
    from sim_pybullet.vehicle import VehicleParams

    fp = VehicleParams().footprint
    arr = log.arrays()
    ego = arr["ego"][i]
    out = [("ego", fp(ego[0], ego[1], ego[3]))]
    for name, a in zip(log.agent_names, arr["agents"][i]):
        out.append((name, fp(a[0], a[1], a[2])))
    return out


def trace(scenario: str, seed: int, driver_name: str, *, ckpt: str | None = None, pass_on: bool = False,
          leads_s=(1.0, 2.0, 3.0), lidar_noise_std_m: float = 0.02) -> dict:
    """Run the episode and read its predictions at the leads before its event (module docstring);
    returns the JSON's contents and, under ``"_panels"``, what ``plot`` draws."""
    from observenet.data.generate import perception_ray_region
    from observenet.perception import PerceptionConfig
    from sim_pybullet import scenarios
    from sim_pybullet.lidar import LidarConfig
    from sim_pybullet.runner import run_episode

    from .. import registry

    module = None
    if registry.get(driver_name).needs_model or ckpt is not None:
        from ..model import ObserveNetModule
        from ..weights import DEFAULT_MODEL
        module = ObserveNetModule.load(ckpt or DEFAULT_MODEL)
    driver = make_driver(driver_name, module, temporal={"overtake": {"enabled": True}} if pass_on else None)
    rec = _Recorder(driver)
    lidar = LidarConfig(range_noise_std_m=lidar_noise_std_m, region=perception_ray_region(PerceptionConfig()))
    with scenarios.build(scenario, seed) as sc:
        log = run_episode(sc, rec, lidar_config=lidar, lidar_rng=_episode_seed_rng(scenario, seed))
    arr = log.arrays()
    t_s = arr["t_s"]
    t_event, kind = event_time(t_s, arr["ego"][:, 2], log.contacts)
    i_event = int(np.argmin(np.abs(t_s - t_event)))
    grid: GridSpec = driver.grid
    frame_dt = float(driver.predictor.frame_dt_s)
    bodies = _bodies(log, i_event)
    result = {"scenario": scenario, "seed": seed, "driver": driver_name, "event": kind,
              "t_event_s": round(t_event, 2), "end_reason": log.end_reason,
              "other": log.contacts[0].name if log.contacts else None, "leads": []}
    panels = []
    times = np.array(sorted(rec.predictions))
    for lead in leads_s:
        t_pred = round(float(t_s[i_event]) - lead, 3)
        step = int(round(lead / frame_dt)) - 1
        if len(times) == 0 or step < 0 or step >= driver.predictor.k:
            continue
        t_near = float(times[np.argmin(np.abs(times - t_pred))])
        if abs(t_near - t_pred) > 0.051:
            continue  # no prediction at that tick (warm-up)
        prob = rec.predictions[t_near][step].astype(np.float32)
        pose = rec.poses[t_near]
        row = {"lead_s": lead, "t_predicted_s": round(t_near, 2), "step_s": (step + 1) * frame_dt, "bodies": {}}
        for name, corners in bodies:
            inside = rasterise_footprints(corners[None], pose, grid) > 0
            row["bodies"][name] = round(float(prob[inside].max()), 3) if inside.any() else None
        result["leads"].append(row)
        panels.append((lead, t_near, prob, pose))
    result["_panels"], result["_bodies"], result["_grid"] = panels, bodies, grid
    return result


def plot(result: dict, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    from ..perception.grid import world_to_ego

    panels, bodies, grid = result["_panels"], result["_bodies"], result["_grid"]
    fig = Figure(figsize=(5 * max(len(panels), 1), 5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, max(len(panels), 1), squeeze=False)
    half = grid.size_m / 2
    for ax, (lead, t_pred, prob, pose) in zip(axes[0], panels):
        # the grid's rows run from +x (ahead) down, its columns from +y (left) to the right
        ax.imshow(prob, cmap="magma", vmin=0, vmax=1, extent=(half, -half, grid.x_max_m - grid.size_m, grid.x_max_m))
        for name, corners in bodies:
            c = world_to_ego(corners, pose)
            c = np.vstack([c, c[:1]])
            ax.plot(c[:, 1], c[:, 0], color="cyan" if name == "ego" else "lime", lw=1.5)
            ax.text(c[0, 1], c[0, 0], name, color="white", fontsize=7)
        ax.set(title=f"made at {t_pred:.1f} s for {lead:g} s ahead", xlabel="left (m)", ylabel="ahead (m)",
               xlim=(half, -half), ylim=(grid.x_max_m - grid.size_m, grid.x_max_m))
    fig.suptitle(f"{result['scenario']} seed {result['seed']} {result['driver']}: {result['event']} at "
                 f"{result['t_event_s']:.1f} s (true bodies then: ego cyan, others green)")
    fig.savefig(path, dpi=100, facecolor="white")
    return path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m observenet.eval.trace", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--driver", default="observenet")
    p.add_argument("--ckpt", default=None, help="a shipped name or a checkpoint (default: the default shipped model for learned drivers)")
    p.add_argument("--pass", dest="pass_on", action="store_true", help="the pass decision on")
    p.add_argument("--out", type=Path, default=Path("outputs/trace"))
    a = p.parse_args(argv)
    from sim_pybullet.scenarios import SCENARIOS

    from .. import registry
    if a.scenario not in SCENARIOS:
        p.error(f"--scenario {a.scenario!r} is unknown; choose from {', '.join(SCENARIOS)}")
    if a.driver not in registry.names():
        p.error(f"--driver {a.driver!r} is unknown; choose from {', '.join(registry.names())}")
    result = trace(a.scenario, a.seed, a.driver, ckpt=a.ckpt, pass_on=a.pass_on)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = a.out / f"trace_{a.scenario}_{a.driver}_seed{a.seed:03d}"
    plot(result, stem.with_suffix(".png"))
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    stem.with_suffix(".json").write_text(json.dumps(public, indent=1))
    print(json.dumps(public))
    return public


__all__ = ["event_time", "main", "plot", "trace"]


if __name__ == "__main__":
    main()
