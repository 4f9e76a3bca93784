# @package _global_
# Ablation study point: ObserveNet Control with a 20 s horizon (with and without the EKF).
defaults:
  - override /horizon: 20s
  - override /ablation: none
weights: h20s  # the shipped model that train=false drives
