# @package _global_
# Ablation study point: ObserveNet Control with a 10 s horizon (with and without the EKF).
defaults:
  - override /horizon: 10s
  - override /ablation: none
weights: h10s  # the shipped model that train=false drives
