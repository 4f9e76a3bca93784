"""Training throughput of ``python train.py`` at several commits, side by side on this host.

    python scripts/train_throughput.py --data-dir ~/.cache/observenet/datasets/<hash> \
        --commits d9da5cd HEAD --batches 60 --rounds 2 [-- extra train.py overrides]

Each commit is checked out into a temporary ``git worktree`` and runs ``train.py`` for one
epoch of ``--batches`` training batches (no validation, no test) on the same dataset. Commits
alternate round by round, so a host that speeds up or slows down mid-run biases none of them.
Prints one line per run and the median samples/s per commit, with its ratio to the first.
Epoch 0's first batches pay for worker start-up and allocation: the figure is
``timing.json``'s samples/s of that one epoch, which includes them for every commit alike.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_once(tree: Path, data_dir: Path, batches: int, run_dir: Path, extra: list[str]) -> float:
    cmd = [sys.executable, "train.py", f"data.data_dir={data_dir}", f"run_dir={run_dir}", "trainer.max_epochs=1",
           f"trainer.limit_train_batches={batches}", "trainer.limit_val_batches=0", "run_test=false",
           "callbacks.progress_bar=false", *extra]
    subprocess.run(cmd, cwd=tree, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = json.loads((run_dir / "timing.json").read_text())
    return float(rows[-1]["samples_per_s"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, required=True)
    p.add_argument("--commits", nargs="+", required=True)
    p.add_argument("--batches", type=int, default=60)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("extra", nargs="*", help="train.py overrides for every commit (after --)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="train_throughput_") as tmp:
        trees = {}
        for c in args.commits:
            tree = Path(tmp) / f"tree_{len(trees)}"
            subprocess.run(["git", "worktree", "add", "--detach", str(tree), c], cwd=REPO, check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            trees[c] = tree
        try:
            results: dict[str, list[float]] = {c: [] for c in args.commits}
            for r in range(args.rounds):
                for c, tree in trees.items():
                    sps = run_once(tree, args.data_dir.expanduser(), args.batches,
                                   Path(tmp) / f"run_{r}_{len(results[c])}_{c}", args.extra)
                    results[c].append(sps)
                    print(f"round {r} {c}: {sps:.1f} samples/s", flush=True)
            base = statistics.median(results[args.commits[0]])
            for c, v in results.items():
                m = statistics.median(v)
                print(f"{c}: median {m:.1f} samples/s over {len(v)} runs, {m / base:.2f}x {args.commits[0]}")
        finally:
            for tree in trees.values():
                subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


if __name__ == "__main__":
    main()
