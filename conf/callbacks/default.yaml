checkpoint:
  monitor: val/loss
  save_top_k: 1
  every_n_train_steps: 500   # a mid-epoch checkpoint too, so a killed run loses little
  save_last: true
progress_bar: true
