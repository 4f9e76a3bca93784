# Dataset generation: python -m observenet.data.generate [overrides]
#   e.g. n_samples=2000 workers=2 out_dir=outputs/datasets/small
# Cluster: one job per share of the shards, e.g. a Hydra multirun with a launcher plugin:
#   python -m observenet.data.generate -m shard_index=0,1,2,3 num_shards=4 out_dir=/shared/ds
defaults:
  - generate_schema
  - _self_

scenarios: [overtake, opposite, side_cutoff_left, side_cutoff_right, rear_passby, multi_vehicle]
n_samples: 90000         # lidar + state pairs at the 10 Hz tick
samples_per_shard: 3000  # one shard: one resumable unit of work
seed: 0
out_dir: null            # null: outputs/datasets/<hash of the generation spec>
workers: 2
shard_index: 0
num_shards: 1
lidar_noise_std_m: 0.02  # Gaussian range noise, m
grid:                    # observenet.perception.GridSpec
  size_m: 102.4          # 128 x 128 cells of 0.8 m: a car 50 m ahead is inside
  resolution_m: 0.8
perception: {}           # observenet.perception.PerceptionConfig overrides (T_d, V_L, V_H, FoV, backend)

hydra:
  run:
    dir: outputs/generate/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/generate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
