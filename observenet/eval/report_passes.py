"""The pass decision's choices in an evaluation's episodes: when it pulled out, what it saw then,
how each pass ended, and when each oncoming car came within the lidar's range.

    python -m observenet.eval.report_passes OUT_DIR [--scenario overtake] [--driver oracle_cv] [--failed]

reads ``OUT_DIR/series/*.npz`` (episodes run with ``+temporal.overtake.enabled=true``: their
``pass_*`` series) and ``OUT_DIR/episodes.csv``; ``--failed``: only the episodes that collided
or did not complete the route.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from observenet.planning.overtake import PHASES
from sim_pybullet.lidar import LidarConfig
from sim_pybullet.rollout import episode_stem

from .report_csv import is_error, read_episodes


def phase_changes(series) -> list[dict]:
    """One entry per phase change: t_s, the new phase and what the decision saw at that tick
    (free_ahead_m, blocked_ahead_m, leader_gap_m, leader_speed_mps)."""
    phase = np.asarray(series["pass_phase"], np.int64)
    idx = np.flatnonzero(np.diff(phase) != 0) + 1
    out = []
    for i in idx:
        out.append({"t_s": float(series["t_s"][i]), "phase": PHASES[phase[i]],
                    **{k: float(series[f"pass_{k}"][i]) for k in
                       ("free_ahead_m", "blocked_ahead_m", "leader_gap_m", "leader_speed_mps")}})
    return out


def oncoming_in_range(series, range_m: float = LidarConfig.max_range_m) -> list[tuple[int, float]]:
    """(agent index, the first time it was within ``range_m`` ahead of the ego and heading
    against it) for each such agent."""
    ego, agents, t = np.asarray(series["ego"]), np.asarray(series["agents"]), np.asarray(series["t_s"])
    if agents.size == 0:
        return []
    dx = agents[..., 0] - ego[:, None, 0]
    dy = agents[..., 1] - ego[:, None, 1]
    c, s = np.cos(ego[:, None, 3]), np.sin(ego[:, None, 3])
    ahead = dx * c + dy * s
    against = np.cos(agents[..., 2] - ego[:, None, 3]) < -0.5
    near = (ahead > 0) & (np.hypot(dx, dy) <= range_m) & against
    return [(m, float(t[np.argmax(near[:, m])])) for m in range(agents.shape[1]) if near[:, m].any()]


def describe(series) -> str:
    """The episode's pass events as text, one line each, in time order."""
    lines = []
    for ev in phase_changes(series):
        lines.append(f"  {ev['t_s']:6.1f} s  {ev['phase']:<11}  free ahead {ev['free_ahead_m']:5.1f} m, "
                     f"blocked ahead {ev['blocked_ahead_m']:5.1f} m, leader "
                     + ("not seen" if math.isnan(ev["leader_gap_m"]) else
                        f"{ev['leader_gap_m']:4.1f} m ahead at {ev['leader_speed_mps']:.1f} m/s"))
    for m, t in oncoming_in_range(series):
        lines.append(f"  {t:6.1f} s  oncoming agent {m} within the lidar's range")
    return "\n".join(sorted(lines, key=lambda s: float(s.split()[0])))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m observenet.eval.report_passes", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--scenario")
    ap.add_argument("--driver")
    ap.add_argument("--failed", action="store_true", help="only episodes that collided or did not complete")
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    for row in read_episodes(out):
        if is_error(row) or (a.scenario and row["scenario"] != a.scenario) or (a.driver and row["driver"] != a.driver):
            continue
        if a.failed and row["collisions"] == 0 and row["route_completed"]:
            continue
        path = out / "series" / f"{episode_stem(row['scenario'], row['driver'], row['seed'])}.npz"
        if not path.exists():
            continue
        series = np.load(path)
        if "pass_phase" not in series:
            continue
        print(f"{row['scenario']} seed {row['seed']} {row['driver']}: {row['end_reason']}, "
              f"{row['collisions']} collisions, {row.get('passes_completed', 0)} passes completed, "
              f"{row.get('passes_aborted', 0)} aborted")
        print(describe(series))


if __name__ == "__main__":
    main()
