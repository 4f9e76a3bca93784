# Rollout of a driver over scenarios and seeds: python -m sim_pybullet.rollout [overrides]
#   e.g. python -m sim_pybullet.rollout scenario=overtake driver=reference seeds=20 out_dir=DIR
# Writes DIR/episodes.csv (one row per episode, appended as each finishes; a re-run with the
# same out_dir skips the (scenario, seed, driver) rows already there) and, with plot=true,
# one top-view PNG per episode. Schema and value checks: sim_pybullet/config.py.
defaults:
  - rollout_schema       # the typed schema (RolloutConfig), stored in Hydra's ConfigStore
  - scenario: all        # conf/scenario/<name>.yaml; `all` runs every scenario
  - _self_

driver: reference        # a name in sim_pybullet.rollout.DRIVERS
seeds: 2                 # seeds per scenario: first_seed, first_seed + 1, ...
first_seed: 0
out_dir: null            # null: Hydra's run dir (hydra.run.dir below, under outputs/)
plot: true               # one top-view PNG per episode (adds lidar snapshots to the episode)

hydra:
  run:
    # An explicit out_dir is the run dir too, so .hydra/ and the log sit next to episodes.csv.
    dir: ${first_not_none:${out_dir},outputs/rollout/${now:%Y-%m-%d}/${now:%H-%M-%S}}
  sweep:
    dir: multirun/rollout/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
