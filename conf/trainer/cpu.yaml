# The CPU trainer: every value is the TrainerConfig schema's (observenet/config.py), which this
# file does not repeat. precision=auto trains under a bfloat16 autocast on CPUs with native
# bfloat16 (avx512_bf16, AMX) and in float32 elsewhere; train() logs the choice.
