# @package _global_
# Train on the full dataset and report on the opposite scenario: the prediction metrics of its
# test episodes, then its closed-loop table: DWA and ObserveNet Control over 20 seeds.
eval_scenarios: [opposite]
closed_loop:
  enabled: true  # then DWA and ObserveNet Control drive it: closed_loop/final/results.md
