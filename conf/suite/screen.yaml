# @package _global_
# The closed-loop screen: seeds 0-4 of all six scenarios (30 episodes per driver), the same
# report as the full table. python -m observenet.evaluate suite=screen drivers=[dwa,observenet]
defaults:
  - override /scenario: all
seeds: 5
first_seed: 0
