# @package _global_
# Train on the full dataset and report on the side_cutoff_left scenario: the prediction metrics of its
# test episodes, then its closed-loop table: DWA and ObserveNet Control over 20 seeds.
eval_scenarios: [side_cutoff_left]
closed_loop:
  enabled: true  # then DWA and ObserveNet Control drive it: closed_loop/final/results.md
