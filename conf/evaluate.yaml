# Closed-loop evaluation: python -m observenet.evaluate [overrides]
#   python -m observenet.evaluate ckpt=outputs/train/RUN/checkpoints/last.ckpt scenario=overtake seeds=20
#   python -m observenet.evaluate suite=screen drivers=[dwa,const_vel,observenet]   (the shipped h5s, 30 episodes each)
#   python -m observenet.evaluate scenario=all drivers=[dwa,const_vel,oracle] seeds=20 workers=2   (no checkpoint needed)
# Writes out_dir/episodes.csv (one row per scenario, seed and driver, appended as each finishes;
# a re-run with the same out_dir skips those already there), results.csv and results.md (the
# paper's Table I), fig8_<scenario>.png, trajectories_<scenario>.png and, with video=true,
# videos/<scenario>_<driver>_seed<NNN>.mp4. Schema: observenet/config.py (EvaluateConfig).
defaults:
  - evaluate_schema
  - scenario: all          # conf/scenario/<name>.yaml: one scenario or all six
  - _self_
  - suite: null            # screen: seeds 0-4 of all six scenarios; full: seeds 0-19 (conf/suite/)

drivers: [dwa, observenet] # dwa, observenet, no_kalman, next_state_only, const_vel, oracle_cv, oracle, reference
ckpt: null                 # a Lightning checkpoint or a shipped name (observenet/weights); null: the default shipped model
seeds: 20                  # per scenario
first_seed: 0
out_dir: null              # null: Hydra's run dir below
workers: 1                 # parallel episode processes (each loads the checkpoint once)
video: false               # an MP4 per episode: grid, predictions, candidates, plan, reference
max_ticks: null            # cut every episode after this many 0.1 s ticks (smoke tests)
lidar_noise_std_m: 0.02    # m, as in the dataset
oracle_horizon_s: null     # s, the oracles' and const_vel's; null: the checkpoint's horizon, or 5 s without one
real_time: false           # true: NMPC solves also cut at 50 ms of wall/CPU time, as on a car (results then depend on load)
predict_precision: "32"      # "bf16": ObserveNet's forward under a bfloat16 autocast, faster on CPUs with native bfloat16 (AMX); docs/model.md
predict_prior_flow: null     # null: the checkpoint's motion-prior flow (const_vel: it, or farneback); dis: about 3 ms less per predict (docs/model.md)
predict_backend: torch       # onnxruntime: the same forward by ONNX Runtime in about half the time, float32 only (docs/model.md)
temporal: {}                 # TemporalConfig overrides (the drivers that plan with it), e.g. +temporal.offset_slow_fraction=0.7

hydra:
  run:
    dir: ${first_not_none:${out_dir},outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
