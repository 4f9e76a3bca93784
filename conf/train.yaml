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
  - study_point: null    # a point of the ablation study grid (experiment=ablation_study sweeps it)
  - _self_

# Every value is the TrainConfig schema's (observenet/config.py); this file only composes the
# groups. python train.py --cfg job prints the composed config.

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
