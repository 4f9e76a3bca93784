# Lightning's DDP: all GPUs of a node (devices), several nodes with num_nodes under torchrun or SLURM.
defaults:
  - cpu
  - _self_
accelerator: gpu
devices: -1
strategy: ddp
num_nodes: 1
precision: 16-mixed
