"""``python -m observenet.model.bench [--core convgru] [--horizon-s 5] [--device cpu]``: one JSON
line with ObserveNet's training throughput (samples/s on synthetic batches, all threads) and
the latency of ``ObserveNetModule.predict`` for one window on one CPU thread (warping the
Augmented Memory, rasterising the route, the motion prior and the forward pass), in float32 and
under a bfloat16 autocast (``predict(..., precision="bf16")``) and by ONNX Runtime (``_onnxruntime``
keys: ``predict(..., backend="onnxruntime")``), with the motion prior's flow of
``--prior-flow`` (``predict_*`` keys) and, as the baseline measured in the same run, each other
flow (``predict_<flow>_*`` keys), all timed round-robin in one loop."""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
import torch

from ..malloc import keep_freed_memory
from ..memory import AugmentedMemory
from ..perception.motion import FLOWS
from ..precision import PREDICT_PRECISIONS
from .system import ObserveNetModule


def _batch(b: int, tau_i: int, k: int, cells: int, device: str, rng: np.random.Generator) -> dict:
    def grids(n):
        return torch.from_numpy((rng.random((b, n, cells, cells)) < 0.012).astype(np.float32)).to(device)
    future = grids(k)
    return {"past_grids": grids(tau_i), "future_grids": future,
            # a few of the occupied cells on moving objects, for the loss's moving_weight
            "future_moving": future * torch.from_numpy(rng.random(tuple(future.shape)) < 0.03).to(device),
            "route": torch.zeros(b, cells, cells, device=device),
            "past_states": torch.from_numpy(rng.normal(size=(b, tau_i, 4)).astype(np.float32)).to(device),
            "future_states": torch.from_numpy(rng.normal(size=(b, k, 4)).astype(np.float32)).to(device)}


def train_throughput(module: ObserveNetModule, batch_size: int, steps: int, device: str, precision: str) -> float:
    rng = np.random.default_rng(0)
    module.to(device).train()
    opt = torch.optim.Adam(module.parameters(), lr=3e-4)
    b = _batch(batch_size, module.hparams.tau_i, module.k, module.grid.cells, device, rng)
    autocast = torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=precision == "bf16")
    times = []
    for i in range(steps + 2):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with autocast:
            loss = module.losses(b)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if i >= 2:  # the first steps pay for allocations and kernel selection
            times.append(time.perf_counter() - t0)
    return batch_size / float(np.median(times))


def _filled_memory(module: ObserveNetModule) -> AugmentedMemory:
    """An Augmented Memory holding ``tau_i`` frames of random grids (about 1.2 % occupied)."""
    cells = module.grid.cells
    rng = np.random.default_rng(1)
    memory = AugmentedMemory(module.hparams.tau_i, module.hparams.frame_dt_s)
    for i in range(module.hparams.tau_i * memory.stride):
        grid = (rng.random((cells, cells)) < 0.012).astype(np.uint8)
        memory.push(0.1 * i, grid, [1.0 * i, 0.1 * i, 10.0, 0.01 * i])
    return memory


def predict_latency_ms(variants: dict[str, tuple[ObserveNetModule, str, str]],
                       repeats: int) -> dict[str, tuple[float, float]]:
    """(median, p95) ms of one ``predict`` on one CPU thread for each variant
    (name: (module, precision, backend)),
    with glibc's malloc keeping freed memory (``observenet.malloc``) as the closed loop's driver does.

    The variants are timed round-robin, one call each per round in a rotating order, so that
    warm-up and the host's load drifts fall on all of them alike rather than on the first one timed.
    """
    route = np.stack([np.linspace(-50, 150, 200), np.zeros(200)], 1)
    calls = []
    for name, (module, precision, backend) in variants.items():
        module.to("cpu").eval()
        calls.append((name, module, {"precision": precision, "backend": backend}, _filled_memory(module)))
    times: dict[str, list[float]] = {name: [] for name in variants}
    keep_freed_memory()  # as ObserveNetDriver does: no fresh pages faulted in every call
    threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # the motion prior's flow too: one thread means one (as observenet.bench)
    try:
        for _, module, kw, memory in calls:  # warm-up: allocations, kernel selection, the ONNX export
            for _ in range(2):
                module.predict(memory, route, **kw)
        for r in range(repeats):
            for j in range(len(calls)):
                name, module, kw, memory = calls[(r + j) % len(calls)]
                t0 = time.perf_counter()
                module.predict(memory, route, **kw)
                times[name].append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(threads)
        cv2.setNumThreads(cv_threads)
    return {name: (float(np.median(t)), float(np.percentile(t, 95))) for name, t in times.items()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--core", default="convgru", choices=["convgru", "gru"])
    p.add_argument("--horizon-s", type=float, default=5.0)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="32", choices=["32", "bf16"])
    p.add_argument("--prior-flow", default="farneback", choices=FLOWS)
    a = p.parse_args(argv)
    torch.manual_seed(0)
    module = ObserveNetModule(horizon_s=a.horizon_s, core=a.core, prior_flow=a.prior_flow)
    out = {"core": a.core, "horizon_s": a.horizon_s, "prior_flow": a.prior_flow, "n_parameters": module.n_parameters,
           "device": a.device, "precision": a.precision, "batch_size": a.batch_size,
           "train_threads": torch.get_num_threads(),
           "train_samples_per_s": round(train_throughput(module, a.batch_size, a.steps, a.device, a.precision), 1)}
    if a.device == "cpu":
        out["predict_threads"] = 1
        variants = {}
        for flow in [a.prior_flow] + [f for f in FLOWS if f != a.prior_flow]:  # the others: baselines
            timed = module if flow == a.prior_flow else ObserveNetModule(
                horizon_s=a.horizon_s, core=a.core, prior_flow=flow)
            flow_tag = "" if flow == a.prior_flow else f"_{flow}"
            for precision in PREDICT_PRECISIONS:  # float32 and bfloat16, eager
                variants[flow_tag + ("" if precision == "32" else f"_{precision}")] = (timed, precision, "torch")
            variants[flow_tag + "_onnxruntime"] = (timed, "32", "onnxruntime")  # float32 by ONNX Runtime
        for tag, (median, p95) in predict_latency_ms(variants, a.repeats).items():
            out.update({f"predict{tag}_ms_median": round(median, 2), f"predict{tag}_ms_p95": round(p95, 2)})
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
