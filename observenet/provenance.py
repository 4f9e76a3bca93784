"""Where a result came from: the command, commit and CPU of a training, a dataset generation or
an evaluation, kept in ``<dir>/run_info.json`` beside what they wrote.

``python -m observenet.weights export`` copies them into a shipped model's card (the training's,
and those of the on-policy datasets it read); ``python -m observenet.weights screen`` takes the
evaluation's commit.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import torch

PACKAGE_ROOT = Path(__file__).resolve().parent


def git_commit() -> str | None:
    """HEAD of the checkout this package runs from, ``-dirty`` when tracked files differ."""
    import subprocess

    root = PACKAGE_ROOT.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], cwd=root, timeout=10).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), with the core count torch sees."""
    import platform

    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cores"


def command_line(argv: list[str] | None = None) -> str:
    """The command as a user types it: ``python train.py ...``, or ``python -m observenet.evaluate
    ...`` for a module of this package (whose ``argv[0]`` is the module's file)."""
    import shlex

    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return "python"
    head, path = shlex.quote(argv[0]), Path(argv[0]).resolve()
    if path.suffix == ".py" and path.is_relative_to(PACKAGE_ROOT):
        parts = path.relative_to(PACKAGE_ROOT.parent).with_suffix("").parts
        head = "-m " + ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
    return " ".join(["python", head] + [shlex.quote(a) for a in argv[1:]])


def short_commit(commit: str | None) -> str | None:
    """``ffd0567`` from ``ffd0567d03f1...`` (a ``-dirty`` suffix stays)."""
    if not commit:
        return None
    head, dirty, _ = commit.partition("-dirty")
    return head[:7] + ("-dirty" if dirty else "")


class RunInfo:
    """``<run_dir>/run_info.json``: the command, commit, CPU and the given fields of every (re)start,
    the first start's command and commit on top; a training adds its fit's wall time, summed
    over its starts."""

    def __init__(self, run_dir: Path | str):
        self.path = Path(run_dir) / "run_info.json"
        self.data = read_run_info(run_dir)

    def start(self, **fields) -> None:
        starts = self.data.setdefault("starts", [])
        starts.append({"command": command_line(), "commit": git_commit(), "cpu": cpu_model(),
                       "threads": torch.get_num_threads(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **fields})
        self.data.update({k: starts[0][k] for k in ("command", "commit")})  # the run's first start
        self.data.update({k: starts[-1][k] for k in ("cpu", "threads")} | fields)
        self.write()

    def add_fit_wall(self, seconds: float) -> None:
        self.data["train_wall_s"] = float(self.data.get("train_wall_s", 0.0)) + seconds
        self.write()

    def write(self) -> None:
        """Through ``run_info.json.<pid>.partial`` and a rename, as the dataset's own text files:
        shard jobs of one dataset may end side by side, and a kill leaves no half-written file."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.partial")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)


def read_run_info(run_dir: Path | str) -> dict:
    """``<run_dir>/run_info.json`` as a dict; empty when it is missing or unreadable."""
    path = Path(run_dir) / "run_info.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}
