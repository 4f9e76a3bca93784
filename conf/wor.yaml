# World on Rails: python -m observenet.wor.train stage=<ego_model|values|policy> [key=value]
#   python -m observenet.wor.train                                  random-action transitions + the ego model's fit
#   python -m observenet.wor.train transitions.episodes=8 fit.steps=100     a small one
#   python -m observenet.wor.train stage=values ego_params=<ego_model out_dir>   action values of dataset windows
#   python -m observenet.wor.train stage=policy ego_params=<the same>            the distilled policy on them
# ego_model and values are cached by the digest of their settings ($OBSERVENET_CACHE/wor/...): the
# same command again returns the report, a killed one resumes where it stopped. The policy
# resumes with run_dir=<its run dir> ckpt_path=last.
# Every value is the WORTrainConfig schema's (observenet/config.py, defaults from observenet/wor/config.py).
defaults:
  - wor_schema
  - data: default          # data=small, data=tiny (tests)
  - trainer: cpu            # trainer=gpu: one GPU (conf/trainer/)
  - _self_

hydra:
  run:
    dir: outputs/wor/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/wor/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
