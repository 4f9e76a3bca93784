"""The precisions and backends of ``ObserveNetModule.predict`` (torch-free, so that an evaluation checks its
settings without importing torch). "bf16": the forward under a bfloat16 autocast, for CPUs with
native bfloat16 matrix units (Intel AMX, avx512_bf16): 1.3x faster for one window here;
elsewhere it is emulated and slower."""

PREDICT_PRECISIONS = ("32", "bf16")

# "torch": the eager forward (every precision); "onnxruntime": the forward exported to ONNX and run
# by ONNX Runtime (float32 only; about half the time for one window on one thread, README)
PREDICT_BACKENDS = ("torch", "onnxruntime")
