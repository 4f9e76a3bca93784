# @package _global_
# Train on the full dataset and report on the side_cutoff_right scenario: the prediction metrics of its
# test episodes (and, with the closed-loop evaluation, its driving table).
eval_scenarios: [side_cutoff_right]
