# Local parallel multirun (hydra-joblib-launcher: pip install -e '.[cluster]'): each job runs in a
# joblib process, as a cluster would run them, so a single machine can test a fan-out. Sweeps:
#
#   python train.py -m +experiment=ablation_study hydra/launcher=local
#
# and the dataset generation's shards:
#
#   python -m observenet.data.generate -m hydra/launcher=local \
#       shard_index=0,1 num_shards=2 workers=1 out_dir=outputs/datasets/fanout
#
# (the plugin's own config works too: hydra/launcher=joblib hydra.launcher.n_jobs=2).
# workers=1: the launcher's processes are the parallelism; n_jobs of them run at once.
defaults:
  - joblib
  - _self_

n_jobs: 2
