# Dataset generation: python -m observenet.data.generate [overrides]
#   e.g. n_samples=2000 workers=2 out_dir=outputs/datasets/small
#
# Fan-out: a job generates the shards k with k % num_shards == shard_index; a Hydra multirun
# over shard_index runs the jobs through a launcher plugin (pip install -e '.[cluster]'):
#   one machine, parallel processes (conf/hydra/launcher/local.yaml, hydra-joblib-launcher):
#     python -m observenet.data.generate -m hydra/launcher=local shard_index=0,1 num_shards=2 \
#         workers=1 out_dir=outputs/datasets/fanout
#   SLURM array (conf/hydra/launcher/slurm.yaml, hydra-submitit-launcher):
#     python -m observenet.data.generate -m hydra/launcher=slurm shard_index='range(0,30)' \
#         num_shards=30 out_dir=/shared/datasets/ds90k hydra.launcher.partition=<partition>
#   (without a launcher, -m runs the jobs one after the other in this process). Give every job
#   the same out_dir (shared file system) and the same generation settings.
# The dataset's meta.json (shard list and counts; the datasets are read through it) is written
# by every job that, after renaming its own shards into place, finds all shards there: the job
# that finishes last completes the dataset, whatever the order. Finalise step, for when a job
# was lost or killed (or a file system shows other nodes' renames late): run the same command
# once more as a single job, e.g.
#     python -m observenet.data.generate out_dir=/shared/datasets/ds90k workers=2
# It verifies the complete shards (checksums) and skips them, regenerates any missing or broken
# one, and writes meta.json. Shards are a pure function of (config, index): any job order,
# any machine, re-runs and kills give the same bytes (tests/test_generate_faults.py).
defaults:
  - generate_schema
  - _self_

# Every value but the grid is the GenerateConfig schema's (observenet/config.py).
grid:                    # observenet.perception.GridSpec
  size_m: 102.4          # 128 x 128 cells of 0.8 m: a car 50 m ahead is inside
  resolution_m: 0.8

hydra:
  run:
    dir: outputs/generate/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/generate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
