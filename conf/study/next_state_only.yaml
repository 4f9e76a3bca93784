# @package _global_
# Ablation study point: control on the predicted next state only (one branch, no planner, no EKF).
defaults:
  - override /ablation: next_state_only
