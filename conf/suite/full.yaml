# @package _global_
# The full table: seeds 0-19 of all six scenarios.
defaults:
  - override /scenario: all
seeds: 20
first_seed: 0
