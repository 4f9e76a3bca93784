# ObserveNet (observenet/model/network.py) and its training loss (observenet/model/system.py).
core: convgru            # convgru (spatial recurrent core) | gru (GRU over flattened features)
enc_channels: [24, 48]   # encoder channels at 1/4 and 1/8 of the grid resolution
hidden_channels: 32      # recurrent state
branch_channels: 16      # per output branch k
motion_prior: true       # branch k also sees the constant-velocity (optical flow) extrapolation of the input
prior_flow: farneback   # its flow: farneback (~3.6 ms) | farneback_half (~1 ms) | dis (~0.8 ms; README)
grid_loss: bce           # mse (the paper's) | bce (weighted) | focal
pos_weight: 1.0          # weight of occupied cells (about 1 % of the grid) in bce / focal (measured, see README)
focal_gamma: 2.0
moving_weight: 20.0      # the loss of cells on moving objects (a few of 16,384) counts 1 + this times at 1 s,
moving_weight_exponent: 0.5  # ... times (t_k / 1 s)^this at future step t_k (measured, see README)
state_loss_weight: 1.0
lr: 3.0e-4               # Adam, as in the paper
weight_decay: 0.0
lr_decay_epochs: 0       # cosine decay of lr to 0 over the last N of trainer.max_epochs; 0: constant lr
