# @package _global_
# Ablation study point: control on the predicted next state only (one branch, no planner, no EKF).
defaults:
  - override /ablation: next_state_only
weights: next_state_only  # the shipped model that train=false drives
