# Training: python train.py [+experiment=NAME] [group=option] [key=value]
#   python train.py +experiment=quickstart          small dataset, a few epochs (< 15 min on 2 cores)
#   python train.py horizon=10s ablation=no_kalman
#   python train.py -m horizon=1s,2s,5s,10s,20s     a sweep, one run per horizon
#   python train.py +experiment=overtake             train, then the overtake table (DWA vs ObserveNet)
#   python train.py -m +experiment=ablation_study    the paper's ablations; <sweep dir>/summary.md
# Resume an interrupted run: python train.py run_dir=<its run dir> ckpt_path=last
defaults:
  - train_schema
  - data: default
  - model: observenet
  - trainer: cpu
  - callbacks: default
  - logger: csv
  - horizon: 5s
  - ablation: none
  - study: null          # a point of the ablation study grid (experiment=ablation_study sweeps it)
  - _self_

frame_dt_s: 0.5   # s between predictor frames (a multiple of the 0.1 s control tick)
tau_i: 5          # past frames in (2 s of history at 0.5 s)
seed: 0
ckpt_path: null   # last: resume from <run_dir>/checkpoints/last.ckpt; or a path
run_test: true
eval_scenarios: []
run_dir: null     # null: Hydra's output directory below

# The closed-loop evaluation at the end of fit (observenet/eval/callback.py): drives the
# scenarios with DWA and ObserveNet Control and writes <run_dir>/closed_loop/final/results.md.
closed_loop:
  enabled: false          # the scenario experiments and paper_table switch it on
  scenarios: []           # []: eval_scenarios, or all six when that is empty too
  drivers: [dwa, observenet]  # observenet = the run's ablation driver (no_kalman, next_state_only)
  seeds: 20               # per scenario
  first_seed: 0
  every_n_epochs: null    # also after every n-th validation; null: only at the end of fit
  workers: 1              # parallel episode processes
  video: false            # an MP4 per episode
  max_ticks: null         # cut episodes short (smoke tests)

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    # after a multirun: <sweep dir>/summary.csv, summary.md and the Fig. 10 plots over its runs
    sweep_summary:
      _target_: observenet.eval.sweep.SweepSummary
