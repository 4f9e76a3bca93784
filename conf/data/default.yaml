# The full dataset: 90K lidar+state pairs of all six scenarios (generated once, then cached).
data_dir: null          # null: $OBSERVENET_CACHE/datasets/<hash of the generation spec> (~/.cache/observenet)
scenarios: [overtake, opposite, side_cutoff_left, side_cutoff_right, rear_passby, multi_vehicle]
n_samples: 90000
samples_per_shard: 3000
seed: 0
lidar_noise_std_m: 0.02 # m
generate_workers: 2
grid:
  size_m: 102.4         # 128 x 128 cells of 0.8 m: a car 50 m ahead is inside
  resolution_m: 0.8
  forward_offset_m: 0.0
perception: {}
batch_size: 32
num_workers: 2
pin_memory: false
split_seed: 0
eval_window_stride: 1   # validate / test on every n-th window (neighbours are 0.1 s apart)
