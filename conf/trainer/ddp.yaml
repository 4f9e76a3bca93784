# Lightning's DDP: one process per device, gradients all-reduced every step; rank 0 writes the
# checkpoints, logs and timing.json of run_dir (the global samples/s and world_size in it).
#
#   One machine, all GPUs (NCCL):     python train.py trainer=ddp                  (devices: -1)
#                       N of them:    python train.py trainer=ddp trainer.devices=N
#   CPU processes (gloo), e.g. a test: python train.py trainer=ddp trainer.accelerator=cpu \
#                                         trainer.devices=2 trainer.precision=32-true trainer.num_threads=1
#     (CPU wants an explicit count, not -1; 16-mixed on CPU would run as bf16-mixed)
#   Several nodes: the same command on every node, trainer.devices=<GPUs per node>
#     trainer.num_nodes=M, started by a launcher that sets the ranks:
#       torchrun --nnodes=M --nproc_per_node=N --rdzv_backend=c10d --rdzv_endpoint=<host>:29500 \
#         train.py trainer=ddp trainer.devices=N trainer.num_nodes=M run_dir=/shared/train/<run>
#       SLURM (#SBATCH --nodes=M --ntasks-per-node=N --gpus-per-node=N):
#         srun python train.py trainer=ddp trainer.devices=N trainer.num_nodes=M run_dir=/shared/train/<run>
#     Pass run_dir on a file system every node sees: each process resolves Hydra's timestamped
#     output dir itself. Resume as for one device: the same command with ckpt_path=last.
# Without torchrun/SLURM Lightning starts ranks 1.. by re-running the command line (with
# hydra.run.dir set to rank 0's dir and hydra.output_subdir=null); so no `-m` sweeps with this
# strategy: a child would start the whole sweep again (launch one job per run instead).
# The effective batch is data.batch_size x devices x num_nodes; each process sees its share of
# the windows per epoch, so steps per epoch shrink by the world size.
defaults:
  - cpu
  - _self_
accelerator: gpu
devices: -1
strategy: ddp
precision: 16-mixed
