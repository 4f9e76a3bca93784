# @package _global_
# The paper's ablation study (section IV.C, Fig. 10), as a sweep:
#   python train.py -m +experiment=ablation_study [hydra/launcher=local]
#   python train.py -m +experiment=ablation_study train=false   the shipped models, no training
#   (or python -m observenet.evaluate study=ablation: DWA once, not per point)
# One training run per study point: horizons 1, 2, 5, 10, 20 s (each evaluated with and without
# the EKF, the no_kalman driver needs no training of its own) and next_state_only (one branch,
# the predicted next state as the NMPC reference). At the end <sweep dir>/summary.csv,
# summary.md, fig10_ect_vs_horizon.png and fig10_collisions_vs_horizon.png.
closed_loop:
  enabled: true
  scenarios: [overtake, opposite, side_cutoff_left, side_cutoff_right, rear_passby, multi_vehicle]
  drivers: [dwa, observenet, no_kalman]
  seeds: 20
hydra:
  sweeper:
    params:
      study_point: h1s,h2s,h5s,h10s,h20s,next_state_only
