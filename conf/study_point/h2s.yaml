# @package _global_
# Ablation study point: ObserveNet Control with a 2 s horizon (with and without the EKF).
defaults:
  - override /horizon: 2s
  - override /ablation: none
weights: h2s  # the shipped model that train=false drives
