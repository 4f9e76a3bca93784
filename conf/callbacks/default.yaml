# Checkpointing and the progress bar: every value is the CallbacksConfig schema's
# (observenet/config.py), e.g. callbacks.checkpoint.every_n_train_steps=500 also writes
# checkpoints/rolling.ckpt every N steps, so a killed run loses fewer than N steps.
