"""Records tests/data/window_opposite_seed13.npz: the first 64 ticks (0-6.3 s) of ``tracked_cv``
in the opposite scenario, seed 13, where the oncoming car has swerved into the ego's lane and
sits 0.4 m left of the ego's axis, 43 m ahead at 6.3 s. The planner's defaults squeeze past it on
the right; the wide-gap rule (``TemporalConfig.gap_clearance_m``) keeps more room.

    python tests/data/record_window_opposite.py

Per tick: t_s, the ego state ``[x, y, v, phi]``, the steering, the occupancy grid the driver
perceived (bit-packed) and the oncoming car's true ``[x, y, phi, v]``; plus the route and the
reference speed. tests/test_planning.py replays these ticks into fresh drivers in place of
their perception.
"""

from pathlib import Path

import numpy as np

from observenet.data.generate import perception_ray_region
from observenet.eval.closed_loop import _episode_seed_rng, make_driver
from observenet.perception import PerceptionConfig
from sim_pybullet import scenarios
from sim_pybullet.lidar import LidarConfig
from sim_pybullet.runner import run_episode

LAST_TICK_S = 6.3


def main() -> None:
    driver = make_driver("tracked_cv")
    ticks = []
    inner_perceive = driver.perceive
    lidar = LidarConfig(range_noise_std_m=0.02, region=perception_ray_region(PerceptionConfig()))
    with scenarios.build("opposite", 13) as sc:
        car = sc.traffic[0].vehicle

        def perceive(obs):
            grid = inner_perceive(obs)
            if obs.t_s <= LAST_TICK_S + 1e-6:
                s = car.state()
                ticks.append((obs.t_s, np.array([obs.ego.x_m, obs.ego.y_m, obs.ego.v_mps, obs.ego.phi_rad]),
                              obs.steering_rad, grid.copy(), np.array([s.x_m, s.y_m, s.phi_rad, s.v_mps])))
                route.update(xy=obs.route.points, ref=obs.ref_speed_mps)
            return grid

        route = {}
        driver.perceive = perceive
        run_episode(sc, driver, lidar_config=lidar, lidar_rng=_episode_seed_rng("opposite", 13),
                    max_ticks=int(round(LAST_TICK_S / 0.1)) + 1)
    t, states, steer, grids, truth = zip(*ticks)
    out = Path(__file__).with_name("window_opposite_seed13.npz")
    np.savez_compressed(out, t_s=np.array(t), states=np.array(states), steering_rad=np.array(steer),
                        grids=np.packbits(np.array(grids, np.uint8), axis=-1), cells=grids[0].shape[-1],
                        car=np.array(truth), route_xy=route["xy"], ref_speed_mps=route["ref"])
    print(f"{out}: ticks {t[0]:.1f}-{t[-1]:.1f} s, {out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
