"""Dataset generation killed with SIGKILL at random (seeded) moments, then re-run: the shards
come out byte-identical to an uninterrupted run, and at no moment is there a shard directory
that is incomplete or differs from the uninterrupted one (shards are written under
``shard_N.partial/`` and renamed; meta.json and spec.json through a temporary file)."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from observenet.data.format import DatasetError, read_shard, shard_name
from observenet.data.generate import GenerationSpec, generate

SPEC = GenerationSpec(("overtake", "rear_passby"), n_samples=180, samples_per_shard=30, seed=5)
SHARD_DIR = re.compile(r"shard_\d{5}$")
TEXT_TMP = re.compile(r"\.\d+\.partial$")  # meta.json.<pid>.partial of a job killed mid-write


def _digests(root: Path) -> dict[str, str]:
    """The data's files: not a killed write's temporary, nor run_info.json (the commands that ran)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not TEXT_TMP.search(p.name)
            and p.name != "run_info.json"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref")
    assert generate(SPEC, root, workers=1, progress=False)["complete"]
    return root


def _cli(out: Path, workers: int) -> list[str]:
    return [sys.executable, "-m", "observenet.data.generate", f"scenarios=[{','.join(SPEC.scenarios)}]",
            f"n_samples={SPEC.n_samples}", f"samples_per_shard={SPEC.samples_per_shard}", f"seed={SPEC.seed}",
            f"workers={workers}", f"out_dir={out}", f"hydra.run.dir={out.parent / 'hydra'}"]


def _check_invariants(out: Path, ref: Path) -> int:
    """Every shard directory under its final name is complete, verifies, and is the reference
    shard byte for byte; meta.json, when there, is the reference's. Returns the shard count."""
    if not out.exists():  # killed before it got that far
        return 0
    ref_digests = _digests(ref)
    shards = [p for p in out.iterdir() if p.is_dir() and SHARD_DIR.fullmatch(p.name)]
    for path in shards:
        try:
            read_shard(path, verify=True, grid_shape=(SPEC.grid.cells, SPEC.grid.cells))
        except DatasetError as exc:  # pragma: no cover - the failure this test is for
            pytest.fail(f"{path.name} is under its final name but incomplete: {exc}")
        got = {k: v for k, v in _digests(out).items() if k.startswith(path.name + "/")}
        want = {k: v for k, v in ref_digests.items() if k.startswith(path.name + "/")}
        assert got == want, f"{path.name} differs from the uninterrupted run"
    if (out / "meta.json").exists():
        assert len(shards) == SPEC.n_shards, "meta.json written before every shard was there"
        assert (out / "meta.json").read_bytes() == (ref / "meta.json").read_bytes()
    return len(shards)


def _live_members(pgid: int) -> list[int]:
    """Processes of process group ``pgid`` that still run (zombies, dead but not yet reaped
    by init, do not count)."""
    live = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(entry.name))
    return live


def _group_gone(pgid: int, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _live_members(pgid):
            return True
        time.sleep(0.05)
    return False


def _wait_for_pool(proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Returns once ``proc`` has pool workers (or has ended, or ``timeout_s`` passed)."""
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        if len(_live_members(proc.pid)) > 1:
            return
        time.sleep(0.05)


def _kill_and_resume(out: Path, ref: Path, *, workers: int, kills: int, seed: int,
                     window_s: tuple[float, float], main_only: bool = False) -> list[int]:
    """Runs the CLI ``kills`` times, each killed after a seeded delay drawn from ``window_s``
    (``main_only``: the delay counts from the moment its pool workers run, so that the kill
    lands inside a running pool however long the start takes on a loaded host), then once to
    the end; returns the complete shard count after each kill."""
    rng = np.random.default_rng(seed)
    progress, pool_hit = [], []
    for _ in range(kills):
        proc = subprocess.Popen(_cli(out, workers), start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        delay_s = float(rng.uniform(*window_s))
        if main_only:
            _wait_for_pool(proc)
        try:
            proc.wait(timeout=delay_s)
        except subprocess.TimeoutExpired:
            if main_only:  # only the main process: its pool workers must die with it
                pool_hit.append(len(_live_members(proc.pid)) > 1)
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                gone = _group_gone(proc.pid)
                if not gone:
                    os.killpg(proc.pid, signal.SIGKILL)
                assert gone, "pool workers outlived the killed job"
            else:  # the whole job, as a scheduler or a crash takes it
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        else:
            assert proc.returncode == 0
        progress.append(_check_invariants(out, ref))
    proc = subprocess.run(_cli(out, workers), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _check_invariants(out, ref) == SPEC.n_shards
    assert _digests(out) == _digests(ref)
    assert not [p.name for p in out.iterdir() if p.is_dir() and not SHARD_DIR.fullmatch(p.name)], \
        "a .partial or .stale shard directory was left behind"
    if main_only:
        assert any(pool_hit), "no kill hit a running pool"
    return progress


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume(reference, tmp_path):
    """One worker, the whole process group killed 5 times at seeded moments of the run."""
    out = tmp_path / "ds"
    progress = _kill_and_resume(out, reference, workers=1, kills=5, seed=1, window_s=(1.5, 6.0))
    assert progress == sorted(progress)  # complete shards are kept across kills


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; workers die with the parent on Linux")
def test_sigkill_with_a_process_pool(reference, tmp_path):
    """Two pool workers, more kills; half the time only the main process is killed, and its
    workers must not outlive it (they would go on writing shards the re-run writes too)."""
    out = tmp_path / "ds"
    _kill_and_resume(out / "group", reference, workers=2, kills=6, seed=2, window_s=(1.5, 5.0))
    _kill_and_resume(out / "main", reference, workers=2, kills=6, seed=3, window_s=(0.0, 3.0), main_only=True)


@pytest.mark.slow
def test_kill_between_the_renames_of_a_rebuild(reference, tmp_path):
    """The two windows inside ``write_shard`` that random kills rarely hit, set up by hand: a
    half-written ``.partial`` and a rebuild stopped after the old shard was moved aside."""
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    (out / "meta.json").unlink()
    # shard 0: killed while writing its .partial (some arrays there, no meta.json)
    partial = out / (shard_name(0) + ".partial")
    shutil.copytree(out / shard_name(0), partial)
    (partial / "meta.json").unlink()
    (partial / "routes.npy").write_bytes(b"\x93NUMPY")
    shutil.rmtree(out / shard_name(0))
    # shard 1: a broken shard being rebuilt, killed between os.replace(final, stale) and
    # os.replace(tmp, final)
    os.replace(out / shard_name(1), out / (shard_name(1) + ".stale"))
    shutil.copytree(out / (shard_name(1) + ".stale"), out / (shard_name(1) + ".partial"))
    assert _check_invariants(out, reference) == SPEC.n_shards - 2
    summary = generate(SPEC, out, workers=1, progress=False)
    assert summary["shards_generated"] == 2 and summary["complete"]
    assert _digests(out) == _digests(reference)
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == [shard_name(k) for k in range(SPEC.n_shards)]
