# @package _global_
# A first run on a laptop: 6,000 samples (generated once, about 2 min with 2 workers), 3 epochs
# over all the training windows; about 10 minutes on 2 CPU cores in all.
defaults:
  - override /data: small
  - override /horizon: 5s
data:
  batch_size: 16
trainer:
  max_epochs: 3
  limit_train_batches: 1.0
  limit_val_batches: 1.0
callbacks:
  checkpoint:
    every_n_train_steps: 200
