# Training: python train.py [+experiment=NAME] [group=option] [key=value]
#   python train.py +experiment=quickstart          small dataset, a few epochs (< 15 min on 2 cores)
#   python train.py horizon=10s ablation=no_kalman
#   python train.py -m horizon=1s,2s,5s,10s,20s     a sweep, one run per horizon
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
  - _self_

frame_dt_s: 0.5   # s between predictor frames (a multiple of the 0.1 s control tick)
tau_i: 5          # past frames in (2 s of history at 0.5 s)
seed: 0
ckpt_path: null   # last: resume from <run_dir>/checkpoints/last.ckpt; or a path
run_test: true
eval_scenarios: []
run_dir: null     # null: Hydra's output directory below

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
