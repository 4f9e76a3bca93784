"""The precisions and backends of ``ObserveNetModule.predict`` (torch-free, so that an evaluation checks its
settings without importing torch). "bf16": the forward under a bfloat16 autocast, for CPUs with
native bfloat16 matrix units (Intel AMX, avx512_bf16): 1.3x faster for one window here;
elsewhere it is emulated and slower."""

PREDICT_PRECISIONS = ("32", "bf16")

# "torch": the eager forward (every precision); "onnxruntime": the forward exported to ONNX and run
# by ONNX Runtime (float32 only; about half the time for one window on one thread, README)
PREDICT_BACKENDS = ("torch", "onnxruntime")


def native_bf16_cpu() -> bool:
    """Whether this CPU has native bfloat16 dot products (``avx512_bf16`` or ``amx_bf16`` in
    ``/proc/cpuinfo``); elsewhere bfloat16 is emulated and slower than float32."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


def training_precision(requested: str, accelerator: str) -> str:
    """Lightning's ``precision`` for ``requested``: "auto" is "bf16-mixed" on a CPU with native
    bfloat16 (``native_bf16_cpu``) and "32-true" elsewhere (and on accelerators, whose configs name
    their own); any other value is returned as it is."""
    if requested != "auto":
        return requested
    return "bf16-mixed" if accelerator in ("cpu", "auto") and native_bf16_cpu() else "32-true"
