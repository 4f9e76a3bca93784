# @package _global_
# Ablation study point: ObserveNet Control with a 5 s horizon (with and without the EKF).
defaults:
  - override /horizon: 5s
  - override /ablation: none
weights: h5s  # the shipped model that train=false drives
