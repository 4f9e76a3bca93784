# SLURM fan-out (hydra-submitit-launcher: pip install -e '.[cluster]'). Training sweeps, one job
# per run (each resumable with ckpt_path=last):
#
#   python train.py -m +experiment=ablation_study hydra/launcher=slurm \
#       hydra.launcher.partition=gpu trainer=gpu hydra.launcher.gpus_per_node=1
#
# Dataset generation, one array task per share of the shards; every task is an independent,
# resumable job:
#
#   python -m observenet.data.generate -m hydra/launcher=slurm \
#       shard_index='range(0,30)' num_shards=30 out_dir=/shared/datasets/ds90k \
#       hydra.launcher.partition=cpu
#
# With num_shards equal to the number of shards (n_samples / samples_per_shard, 30 by default)
# a task generates one shard in a single process (a 3000-sample shard takes 1-3 CPU minutes);
# with fewer tasks set workers= to cpus_per_task. out_dir must be on a file system that every
# node sees. The task that finishes last writes the dataset's meta.json; see conf/generate.yaml
# for the finalise step when a task was lost.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 60          # per task; a timed-out task is requeued and resumes (max_num_timeout)
max_num_timeout: 2
signal_delay_s: 60
cpus_per_task: 1         # = workers of the task when it owns several shards
mem_gb: 4
nodes: 1
tasks_per_node: 1
array_parallelism: 64    # tasks running at once
name: observenet
