# One GPU, mixed precision (fp16 autocast, gradient scaling). Repeatable runs: trainer.deterministic=true.
defaults:
  - cpu
  - _self_
accelerator: gpu
precision: 16-mixed
