"""A long evaluation keeps a steady memory footprint (issue 7): every episode releases its
PyBullet client and hands the heap it freed back to the OS, so the RSS after an episode does not
climb with the number of episodes."""

import json
import subprocess
import sys
from pathlib import Path

import pybullet as p
import pytest

from observenet.eval import closed_loop
from observenet.eval.closed_loop import EvalSpec, evaluate

ROOT = Path(__file__).resolve().parents[1]

# Short episodes in a fresh process (the heaps of other tests would hide the growth), printing
# the rss_mb of every row.
RSS_SCRIPT = """
import csv, json, sys
from observenet.eval import closed_loop
from observenet.eval.closed_loop import EvalSpec, evaluate
if sys.argv[2] == "no_trim":  # the behaviour before the fix
    closed_loop.release_memory = lambda: False
evaluate(EvalSpec(scenarios=closed_loop.scenario_list(sys.argv[4].split(",")), drivers=("dwa", "oracle"),
                  seeds=int(sys.argv[3]), out_dir=sys.argv[1], max_ticks=int(sys.argv[5])), progress=False)
with open(sys.argv[1] + "/episodes.csv", newline="") as f:
    print(json.dumps([float(r["rss_mb"]) for r in csv.DictReader(f)]))
"""


def connected_clients(up_to: int = 64) -> list[int]:
    return [c for c in range(up_to) if p.getConnectionInfo(physicsClientId=c)["isConnected"]]


def test_every_episode_releases_its_pybullet_client_and_its_heap(tmp_path, monkeypatch):
    before = connected_clients()
    calls: list[bool] = []
    real = closed_loop.release_memory
    monkeypatch.setattr(closed_loop, "release_memory", lambda: calls.append(real()) or calls[-1])
    open_after: list[list[int]] = []
    evaluate(EvalSpec(scenarios=("opposite",), drivers=("dwa", "oracle", "reference"), seeds=1,
                      out_dir=str(tmp_path), max_ticks=3), progress=False,
             on_row=lambda row: open_after.append(connected_clients()))
    assert open_after == [before] * 3  # no world outlives its episode
    assert len(calls) == 3
    if sys.platform.startswith("linux") and closed_loop._malloc_trim() is not None:
        assert all(calls)


def test_release_memory_returns_freed_heap_pages():
    if closed_loop._malloc_trim() is None:
        pytest.skip("malloc_trim is glibc's")
    closed_loop.release_memory()  # start from a trimmed heap: what is reused below is new RSS
    rss0 = closed_loop._rss_mb()
    # 60 MB in heap-sized blocks with a live one after them: glibc cannot give it back by itself
    blocks = [bytearray(100_000) for _ in range(600)]
    for b in blocks:
        b[::4096] = b"\x01" * len(b[::4096])  # touch every page
    keep = bytearray(100_000)
    del blocks
    freed = closed_loop._rss_mb()
    closed_loop.release_memory()
    assert freed - rss0 > 40  # the freed pages stay resident until the trim
    assert closed_loop._rss_mb() < freed - 40
    del keep


def run_rss(tmp_path: Path, mode: str, seeds: int, scenarios: str = "overtake,multi_vehicle",
            max_ticks: int = 10) -> list[float]:
    out = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(tmp_path / mode), mode, str(seeds), scenarios,
                          str(max_ticks)], cwd=ROOT, capture_output=True, text=True, timeout=3000)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_rss_stays_flat_over_episodes(tmp_path):
    # 8 episodes of 10 ticks, DWA and the oracle; measured after the first episode: +1 to +2 MB
    # with the trim, +44 MB without (437 MB after the second, 450 after the first multi_vehicle)
    rss = run_rss(tmp_path, "trim", seeds=2)
    assert len(rss) == 8
    assert max(rss[1:]) - rss[0] < 10.0, rss


@pytest.mark.slow
def test_rss_stays_flat_over_120_episodes(tmp_path):
    # every scenario, seeds 0-9, DWA and the oracle, 30 ticks each: no climb after the warm-up
    rss = run_rss(tmp_path, "trim", seeds=10, scenarios="all", max_ticks=30)
    assert len(rss) == 120
    warm = rss[12]  # after each scenario and driver once
    assert max(rss[12:]) - warm < 10.0, rss
    assert rss[-1] - rss[0] < 15.0, rss
