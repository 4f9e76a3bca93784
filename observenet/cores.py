"""How worker processes share the machine's cores, for every process pool of the project.

A process runs as many OpenCV and torch threads as the machine has cores. ``workers`` such
processes then run ``workers`` times too many threads, and they contend for the cores (the
window build measured about 5x slower on 2 cores, ``observenet.data.windows``). Each pool
therefore starts its workers with ``limit_threads(threads_per_worker(workers))``. The network's
predictor sets torch to its own ``torch_threads`` (1 by default) when it is built.
"""

from __future__ import annotations

import os


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """The threads each of ``workers`` processes runs so that together they fill ``cores``
    (default: ``available_cores()``) once: ``cores // workers``, at least 1."""
    cores = available_cores() if cores is None else cores
    return max(1, cores // max(1, workers))


def limit_threads(threads: int, torch_threads: bool = True) -> None:
    """Pool worker start-up: OpenCV's and, with ``torch_threads``, torch's intra-op thread pool
    to ``threads`` each. The ONNX backend takes torch's count when it builds its session."""
    import cv2

    cv2.setNumThreads(threads)
    if torch_threads:
        import torch

        torch.set_num_threads(threads)
