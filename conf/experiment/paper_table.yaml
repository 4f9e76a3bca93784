# @package _global_
# The paper's Table I: train on the 90K dataset (horizon 5 s), then drive all six scenarios,
# 20 seeds each, with DWA, ObserveNet Control and the oracle (ground-truth future grids):
#   python train.py +experiment=paper_table
# -> <run_dir>/closed_loop/final/results.md, fig8_<scenario>.png, trajectories_<scenario>.png.
# With a trained checkpoint already at hand, the same table without training:
#   python -m observenet.evaluate ckpt=PATH scenario=all drivers=[dwa,observenet,oracle] seeds=20 workers=2
defaults:
  - override /horizon: 5s
eval_scenarios: []
closed_loop:
  enabled: true
  scenarios: [overtake, opposite, side_cutoff_left, side_cutoff_right, rear_passby, multi_vehicle]
  drivers: [dwa, observenet, oracle]
  seeds: 20
  workers: 2
