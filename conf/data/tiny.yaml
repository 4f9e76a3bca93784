# Tests: a few hundred samples (about 20 s to generate).
defaults:
  - default
  - _self_
scenarios: [overtake, side_cutoff_left]
n_samples: 600
samples_per_shard: 100  # one (cut) episode per shard: 6 episodes -> 4/1/1 split
batch_size: 4
num_workers: 0
generate_workers: 1
