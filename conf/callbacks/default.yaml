checkpoint:
  monitor: val/loss
  save_top_k: 1
  every_n_train_steps: 500   # also checkpoints/rolling.ckpt (overwritten) every N steps: a killed run loses < N steps
  save_last: true
progress_bar: true
