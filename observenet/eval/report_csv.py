"""The CSV files of an evaluation directory: typed reading and atomic writing.

``DIR/episodes.csv`` holds one row per scenario, seed and driver: the columns scenario, seed,
driver, the metric keys of observenet.eval.metrics, end_reason, duration_s, wall_s, video and
error. The same reader serves results.csv and a sweep's per-job files. Every cell comes back
typed by its column: the sets below name the int, bool, string and float columns, and a
column in none of them is typed by what its text looks like.
"""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path
from typing import Any, Sequence

from sim_pybullet.infractions import KINDS as INFRACTION_KINDS

INT_COLUMNS = frozenset({"seed", "collisions", "static_collisions", "nmpc_fallbacks", "planner_fallbacks", "profile_fallbacks"})
INT_COLUMNS = INT_COLUMNS | frozenset(INFRACTION_KINDS)  # the town's infraction counts
BOOL_COLUMNS = frozenset({"route_completed"})
STR_COLUMNS = frozenset({"scenario", "driver", "end_reason", "model", "video", "error", "job", "job_dir", "status",
                         "overrides", "ablation", "horizon", "weights", "seeds", "source"})
FLOAT_COLUMNS = frozenset({"e_ct_m", "e_phi_rad", "e_heading_rad", "e_a_mps2", "e_delta_rad", "completion_pct",
                           "min_gap_m", "min_ttc_s", "tick_ms_median", "tick_ms_p95", "duration_s", "wall_s",
                           "route_completion", "infraction_penalty", "driving_score"})
META_COLUMNS = ("scenario", "seed", "driver", "end_reason", "model", "video", "error")


def _parse_generic(text: str) -> Any:
    s = text.strip()
    if s == "":
        return None
    if s in ("True", "true", "False", "false"):
        return s in ("True", "true")
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    try:
        return float(s)  # also inf, -inf, nan
    except ValueError:
        return text


def _parse_bool(s: str) -> bool | None:
    s = s.strip().lower()
    if s == "":
        return None
    if s in ("true", "1", "yes", "1.0"):
        return True
    if s in ("false", "0", "no", "0.0"):
        return False
    raise ValueError(f"not a bool: {s!r}")


def _parse_cell(key: str, text: str) -> Any:
    """Typed value of one CSV cell; empty cells are None (ints, bools, strings) or nan (floats).
    Raises ValueError on a cell that does not parse as its column's type."""
    if key in STR_COLUMNS:
        return text
    if key in BOOL_COLUMNS:
        return _parse_bool(text)
    if key in INT_COLUMNS:
        s = text.strip()
        if s == "":
            return None
        try:
            return int(s)
        except ValueError:
            f = float(s)
            if not f.is_integer():
                raise
            return int(f)
    if key in FLOAT_COLUMNS:
        s = text.strip()
        return math.nan if s == "" else float(s)
    return _parse_generic(text)


def _typed_row(header: Sequence[str], record: Sequence[str]) -> dict[str, Any]:
    return {k: _parse_cell(k, v) for k, v in zip(header, record)}


def read_csv(path: Path) -> list[dict[str, Any]]:
    """Typed rows of a CSV file; a torn last line (a writer killed mid-row: no final newline, or
    fewer cells than the header, or a cell that does not parse) is dropped."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        return []
    records: list[list[str]] = []
    torn_tail = False
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        for rec in reader:
            records.append(rec)
    except csv.Error:  # e.g. end of file inside a quoted cell
        torn_tail = True
    if not records:
        return []
    header = [h.strip() for h in records[0]]
    body = records[1:]
    ends_clean = text.endswith("\n") and not torn_tail
    rows = []
    for i, rec in enumerate(body):
        last = i == len(body) - 1
        if not any(c.strip() for c in rec):
            continue
        if len(rec) != len(header):
            if last:
                continue  # torn
            rec = (rec + [""] * len(header))[:len(header)]  # a malformed middle row: keep, padded
        try:
            row = _typed_row(header, rec)
        except ValueError:
            if last and not ends_clean:
                continue
            row = {k: _parse_generic(v) if k not in STR_COLUMNS else v for k, v in zip(header, rec)}
        rows.append(row)
    return rows


def read_episodes(dir: str | Path) -> list[dict[str, Any]]:
    """Typed rows of ``DIR/episodes.csv`` (or of the csv file given): ints, floats (inf and nan
    included; empty float cells are nan), bools, strings; a torn last line is dropped."""
    p = Path(dir)
    path = p if p.is_file() else p / "episodes.csv"
    return read_csv(path)


def is_error(row: dict) -> bool:
    """Whether the episode of ``row`` raised (its ``error`` cell is non-empty)."""
    e = row.get("error")
    return e is not None and str(e).strip() != ""


def _cell_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # 'inf', 'nan', full precision
    return str(v)


def write_csv(path: Path, rows: Sequence[dict]) -> Path:
    """Write ``rows`` to ``path`` (columns: every key, in the order first seen; floats at full
    precision), through a temporary file renamed into place so a reader never sees half a file."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell_text(r.get(c)) for c in cols])
    tmp.replace(path)
    return path


__all__ = ["BOOL_COLUMNS", "FLOAT_COLUMNS", "INT_COLUMNS", "META_COLUMNS", "STR_COLUMNS", "is_error",
           "read_csv", "read_episodes", "write_csv"]
