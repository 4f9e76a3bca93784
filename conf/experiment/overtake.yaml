# @package _global_
# Train on the full dataset and report on the overtake scenario: the prediction metrics of its
# test episodes (and, with the closed-loop evaluation, its driving table).
eval_scenarios: [overtake]
