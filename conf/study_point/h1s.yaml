# @package _global_
# Ablation study point: ObserveNet Control with a 1 s horizon (with and without the EKF).
defaults:
  - override /horizon: 1s
  - override /ablation: none
weights: h1s  # the shipped model that train=false drives
