"""Records tests/data/window_overtake_seed0.npz: the 21 ticks of ObserveNet Control (shipped h5s)
in the overtake scenario, seed 0 (the pass off), up to the first tick at which the network
predicts a car (the slow leader) where the ego's body would be 2 s ahead at its present speed
and heading, while the plan it chose keeps clear of it.

    python tests/data/record_window.py

Per tick: t_s, the ego state ``[x, y, v, phi]``, the steering, and the occupancy grid the driver
perceived (bit-packed); plus the route and the reference speed. tests/test_planning.py replays
these ticks into a fresh driver in place of its perception.
"""

from pathlib import Path

import numpy as np

from observenet.data.generate import perception_ray_region
from observenet.eval.closed_loop import _episode_seed_rng, make_driver
from observenet.model import ObserveNetModule
from observenet.perception import PerceptionConfig, rasterise_footprints
from sim_pybullet import scenarios
from sim_pybullet.lidar import LidarConfig
from sim_pybullet.runner import run_episode
from sim_pybullet.vehicle import VehicleParams

AHEAD_S = 2.0
THRESHOLD = 0.3


def blocked(prob: np.ndarray, x_m: float, y_m: float, phi_rad: float, grid) -> bool:
    """Whether the body at (x, y, phi) in the ego frame covers a cell of ``prob`` above THRESHOLD."""
    inside = rasterise_footprints(VehicleParams().footprint(x_m, y_m, phi_rad)[None], np.zeros(3), grid) > 0
    return bool((prob[inside] > THRESHOLD).any())


def main() -> None:
    driver = make_driver("observenet", ObserveNetModule.load("h5s"))
    k = int(round(AHEAD_S / driver.predictor.frame_dt_s)) - 1
    ticks, found = [], {}
    inner_perceive, inner_act = driver.perceive, driver.act_with_diagnostics

    def perceive(obs):
        grid = inner_perceive(obs)
        ticks.append((obs.t_s, np.array([obs.ego.x_m, obs.ego.y_m, obs.ego.v_mps, obs.ego.phi_rad]),
                      obs.steering_rad, grid.copy()))
        return grid

    def act(obs):
        command, diag = inner_act(obs)
        if not found and diag.prediction is not None:
            prob = diag.prediction.grids[k]
            plan = diag.plan
            z = plan.states[min(np.searchsorted(plan.t_s, AHEAD_S), len(plan.t_s) - 1)]
            if blocked(prob, obs.ego.v_mps * AHEAD_S, 0.0, 0.0, driver.grid) and not blocked(prob, *z[[0, 1, 3]], driver.grid):
                found.update(t_s=obs.t_s, ticks=list(ticks[-21:]), route=obs.route.points, ref=obs.ref_speed_mps)
        return command, diag

    driver.perceive, driver.act_with_diagnostics = perceive, act
    lidar = LidarConfig(range_noise_std_m=0.02, region=perception_ray_region(PerceptionConfig()))
    with scenarios.build("overtake", 0) as sc:
        run_episode(sc, driver, lidar_config=lidar, lidar_rng=_episode_seed_rng("overtake", 0))
    if not found:
        raise SystemExit("no such tick in the episode")
    t, states, steer, grids = zip(*found["ticks"])
    out = Path(__file__).with_name("window_overtake_seed0.npz")
    np.savez_compressed(out, t_s=np.array(t), states=np.array(states), steering_rad=np.array(steer),
                        grids=np.packbits(np.array(grids, np.uint8), axis=-1), cells=grids[0].shape[-1],
                        route_xy=found["route"], ref_speed_mps=found["ref"])
    print(f"{out}: ticks {t[0]:.1f}-{t[-1]:.1f} s, {out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
