# Learning by Cheating: python -m observenet.lbc.train [lbc.key=value] [key=value]
#   python -m observenet.lbc.train                                   the privileged teacher
#   python -m observenet.lbc.train lbc.role=student                  the student on the expert (phase 0)
#   python -m observenet.lbc.train lbc.role=student lbc.supervision=teacher lbc.teacher=<teacher ckpt> \
#       lbc.init_from=<phase-0 ckpt>                                 the white-box phase 1
# Resume an interrupted run: python -m observenet.lbc.train run_dir=<its run dir> ckpt_path=last
# Every value is the LBCTrainConfig schema's (observenet/config.py); this file only composes it.
defaults:
  - lbc_schema
  - data: default          # data=small, data=tiny (tests)
  - trainer: cpu            # trainer=gpu: one GPU (conf/trainer/)
  - _self_

hydra:
  run:
    dir: outputs/lbc/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/lbc/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
