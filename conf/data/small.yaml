# The quick-start dataset: 6,000 samples (about 2 min to generate with 2 workers).
defaults:
  - default
  - _self_
n_samples: 6000
samples_per_shard: 1500
