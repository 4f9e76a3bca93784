# ObserveNet (observenet/model/network.py) and its training loss (observenet/model/system.py).
core: convgru            # convgru (spatial recurrent core) | gru (GRU over flattened features)
enc_channels: [24, 48]   # encoder channels at 1/4 and 1/8 of the grid resolution
hidden_channels: 32      # recurrent state
branch_channels: 16      # per output branch k
motion_prior: true       # branch k also sees the constant-velocity (optical flow) extrapolation of the input
grid_loss: bce           # mse (the paper's) | bce (weighted) | focal
pos_weight: 3.0          # weight of occupied cells (about 1 % of the grid) in bce / focal (3: measured, see README)
focal_gamma: 2.0
state_loss_weight: 1.0
lr: 3.0e-4               # Adam, as in the paper
weight_decay: 0.0
