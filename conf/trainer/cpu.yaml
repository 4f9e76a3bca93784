max_epochs: 10           # x 40 % of the windows: 2.6 h on 2 CPU cores (the paper's 10,000: trainer.max_epochs=10000)
accelerator: cpu
devices: 1
strategy: auto
num_nodes: 1
precision: 32-true
limit_train_batches: 0.4 # a fresh random 40 % of the training windows per epoch: neighbours are 0.1 s apart, nearly alike
limit_val_batches: 0.25
limit_test_batches: 1.0
val_check_interval: 1.0
log_every_n_steps: 20
gradient_clip_val: 1.0
fast_dev_run: false
deterministic: false      # true: torch.use_deterministic_algorithms(True), cudnn.benchmark off and
                          # CUBLAS_WORKSPACE_CONFIG=:4096:8 (Lightning); bitwise-repeatable GPU runs, slower
num_threads: null        # torch threads; null: all cores
extra: {}                # any other lightning.Trainer argument
