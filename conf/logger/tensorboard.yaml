name: tensorboard  # tensorboard --logdir <run_dir>/logs
