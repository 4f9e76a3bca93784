"""``python -m observenet.weights``: list, export and annotate the shipped models.

  python -m observenet.weights list
  python -m observenet.weights export <run>/checkpoints/best-....ckpt --name h5s [--force]
  python -m observenet.weights screen h5s <evaluate out_dir | episodes.csv> [--driver observenet] [--commit C]

``export`` writes ``<name>.pt`` (the ``state_dict``, float32) and ``<name>.json`` (the card). It
reads the run's ``prediction_metrics.json``, ``run_info.json`` and ``timing.json`` from the run
directory (the checkpoint's grandparent); with no ``prediction_metrics.json`` there it computes
the metrics on the test split of ``--data-dir`` (default: the run's dataset). Each on-policy
dataset the run read adds its generation command, driver, checkpoint and episode count (its
``run_info.json``, ``spec.json`` and ``meta.json``), and a checkpoint that a shipped model was
exported from is named by that model. ``screen`` records a closed-loop screen's per-scenario
outcome in a card, from an evaluation's directory (its commit from its ``run_info.json``) or
from an ``episodes.csv`` such as one committed under ``docs/experiments/`` (``--commit``).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import torch

from ..provenance import PACKAGE_ROOT, read_run_info, short_commit
from . import CARD_FORMAT, MAX_WEIGHTS_BYTES, WEIGHTS_DIR, WeightsError, paths, read_card, shipped


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if x != x else f"{x:.{digits}f}"


def list_table() -> str:
    """The shipped models as a Markdown table: name, horizon, parameters, data digest, and MSE
    over copy-last's and dynamic IoU (model / constant velocity) at 1 s and 5 s."""
    rows = ["| name | horizon | parameters | data | MSE/copy-last 1 s | 5 s | dyn IoU 1 s (const vel) "
            "| 5 s (const vel) |", "|---|---|---|---|---|---|---|---|"]
    for name in shipped():
        c = read_card(name)
        cells = [name, f"{c.horizon_s:g} s", f"{c.n_parameters:,}", c.data_digest or "-"]
        for t in (1.0, 5.0):
            cells.append(_fmt(c.metric_at("model", "mse", t) / c.metric_at("copy_last", "mse", t)))
        for t in (1.0, 5.0):
            cells.append(f"{_fmt(c.metric_at('model', 'dyn_iou', t), 4)} "
                         f"({_fmt(c.metric_at('const_vel', 'dyn_iou', t), 4)})")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except ValueError as e:
        raise WeightsError(f"{path} is not valid JSON ({e})") from e


def _test_metrics(module, data_dir: Path, batch_size: int = 32) -> dict:
    """The per-step prediction metrics of ``module`` on the test split of ``data_dir``."""
    import lightning as L
    from torch.utils.data import DataLoader

    from ..data.dataset import open_splits

    hp = module.hparams
    splits = open_splits(data_dir, grid=module.grid, tau_i=hp.tau_i, horizon_s=hp.horizon_s,
                         frame_dt_s=hp.frame_dt_s, split_seed=0, with_moving=True,
                         motion_prior=hp.motion_prior and not hp.next_state_only, prior_flow=hp.prior_flow,
                         prior_gap_s=module.net_config.prior_gap_s)
    loader = DataLoader(splits["test"], batch_size=batch_size, num_workers=2)
    L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False).test(module, loader, verbose=False)
    return module.prediction_metrics


def export(ckpt: Path, name: str, *, force: bool = False, data_dir: Path | None = None,
           out_dir: Path = WEIGHTS_DIR) -> tuple[Path, Path]:
    """Writes ``<out_dir>/<name>.pt`` and ``<name>.json`` from a Lightning checkpoint of
    ``ObserveNetModule`` or of ``LBCModule``; refuses to overwrite without ``force``."""
    from ..model.system import ObserveNetModule, read_checkpoint

    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise WeightsError(f"--name {name!r}: use letters, digits, '_' and '-' only (e.g. h5s)")
    pt, card_path = out_dir / f"{name}.pt", out_dir / f"{name}.json"
    if not force and (pt.exists() or card_path.exists()):
        raise WeightsError(f"{pt} or {card_path.name} exists already; pass --force to overwrite it")
    ck = read_checkpoint(ckpt)  # a clear error for a missing or corrupt file
    run_dir = Path(ckpt).resolve().parent.parent
    info = _read_json(run_dir / "run_info.json") or {}
    if "role" in (ck.get("hyper_parameters") or {}):  # an LBC teacher or student (observenet.lbc)
        return _export_lbc(ck, Path(ckpt), run_dir, info, pt, card_path, out_dir, name)
    if "actions" in (ck.get("hyper_parameters") or {}):  # a World on Rails policy (observenet.wor)
        return _export_wor(ck, Path(ckpt), run_dir, info, pt, card_path, out_dir, name)
    module = ObserveNetModule.load_from_checkpoint(str(ckpt), map_location="cpu")
    metrics = _read_json(run_dir / "prediction_metrics.json")
    if metrics is None:
        root = data_dir or (Path(info["data_dir"]) if info.get("data_dir") else None)
        if root is None:
            raise WeightsError(f"{run_dir} has no prediction_metrics.json and no run_info.json naming its dataset; "
                               f"pass --data-dir <dataset> to compute the metrics")
        metrics = _test_metrics(module, root)
    timing = _read_json(run_dir / "timing.json") or []
    val_loss = _val_loss(ck)
    hp = dict(module.hparams)
    card = {
        "name": name, "format": CARD_FORMAT,
        "hparams": hp,
        "n_parameters": module.n_parameters,
        "model": {"horizon_s": hp["horizon_s"], "K": module.k, "tau_i": hp["tau_i"], "frame_dt_s": hp["frame_dt_s"],
                  "grid": {"size_m": module.grid.size_m, "resolution_m": module.grid.resolution_m,
                           "forward_offset_m": module.grid.forward_offset_m, "cells": module.grid.cells},
                  "core": hp["core"], "prior_flow": hp["prior_flow"], "prior_gap_s": hp.get("prior_gap_s"),
                  "motion_prior": hp["motion_prior"]},
        "data_digest": info.get("data_digest"),
        "on_policy_data": _on_policy_provenance(info.get("on_policy_data", [])),  # joined to its train/val splits
        "commit": info.get("commit"),
        "train_wall_s": info.get("train_wall_s", sum(r.get("epoch_s", 0.0) for r in timing) or None),
        "training": {"command": info.get("command"), "epochs": int(ck.get("epoch", -1)) + 1,
                     "steps": int(ck.get("global_step", -1)), "val_loss": val_loss, "cpu": info.get("cpu"),
                     "threads": info.get("threads"), "samples_per_s": [r.get("samples_per_s") for r in timing],
                     "init_from": _init_provenance(info.get("init_from")), "checkpoint": str(ckpt)},
        "prediction_metrics": metrics,
        "screen": None,
    }
    return _write(module, card, pt, card_path, out_dir, name)


def _shipped_name_of(ckpt: str | None) -> str | None:
    """The shipped model that ``ckpt`` names or was exported from (its card's training checkpoint)."""
    if not ckpt:
        return None
    for name in shipped():
        if name == ckpt or (read_card(name).raw.get("training") or {}).get("checkpoint") == str(ckpt):
            return name
    return None


def _init_provenance(init_from: dict | None) -> dict | None:
    """The run's ``init_from`` record, with ``shipped_as`` where its source is a shipped model's."""
    if not init_from:
        return init_from
    name = _shipped_name_of(init_from.get("source"))
    return init_from | ({"shipped_as": name} if name else {})


def _on_policy_provenance(entries: list[dict]) -> list[dict]:
    """Each on-policy dataset's ``{data_dir, digest}`` with what made it, where its directory is
    still there: the generation command and commit, the driver, its checkpoint (``driven_by``: the
    shipped model exported from it), the seed and the episode count."""
    out = []
    for entry in entries:
        root = Path(entry["data_dir"])
        spec, meta, info = _read_json(root / "spec.json") or {}, _read_json(root / "meta.json") or {}, read_run_info(root)
        found = {"command": info.get("command"), "commit": info.get("commit"), "driver": spec.get("driver"),
                 "ckpt": spec.get("ckpt"), "driven_by": _shipped_name_of(spec.get("ckpt")),
                 "seed": spec.get("seed"), "episodes": meta.get("n_episodes")}
        out.append(entry | {k: v for k, v in found.items() if v is not None and k not in entry})
    return out


def _val_loss(ck: dict) -> float | None:
    for cb_key, cb_state in (ck.get("callbacks") or {}).items():
        if cb_key.startswith("ModelCheckpoint") and isinstance(cb_state, dict) and cb_state.get("current_score") is not None:
            return float(cb_state["current_score"])
    return None


def _logged_metrics(run_dir: Path, prefix: str) -> dict[str, float]:
    """The last value of every ``<prefix>`` column of the run's CSV logs."""
    out: dict[str, float] = {}
    for path in sorted((run_dir / "logs").glob("version_*/metrics.csv")):
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                out.update({k: float(v) for k, v in row.items() if k.startswith(prefix) and v not in ("", None)})
    return out


def _logged_test_metrics(run_dir: Path) -> dict[str, float]:
    """The last value of every ``test/`` column of the run's CSV logs (the training's test)."""
    return _logged_metrics(run_dir, "test/")


def _learned_card(system: str, module, ck: dict, ckpt: Path, run_dir: Path, info: dict, name: str,
                  **training: Any) -> dict:
    """The card fields a baseline's checkpoint shares (``system`` ``lbc`` or ``wor``): its
    hyper-parameters, data, commit and the training's cost; ``training`` adds to its block."""
    timing = _read_json(run_dir / "timing.json") or []
    return {
        "name": name, "format": CARD_FORMAT, "system": system,
        "hparams": dict(module.hparams), "n_parameters": module.n_parameters,
        "data_digest": info.get("data_digest"), "commit": info.get("commit"),
        "train_wall_s": info.get("train_wall_s", sum(r.get("epoch_s", 0.0) for r in timing) or None),
        "training": {"command": info.get("command"), "epochs": int(ck.get("epoch", -1)) + 1,
                     "steps": int(ck.get("global_step", -1)), "val_loss": _val_loss(ck), "cpu": info.get("cpu"),
                     "threads": info.get("threads"), "samples_per_s": [r.get("samples_per_s") for r in timing],
                     **training, "checkpoint": str(ckpt)},
        "screen": None,
    }


def _export_lbc(ck: dict, ckpt: Path, run_dir: Path, info: dict, pt: Path, card_path: Path, out_dir: Path,
                name: str) -> tuple[Path, Path]:
    """An LBC checkpoint's weights and card: the card says ``"system": "lbc"`` and holds the test
    split's waypoint errors (against the expert, and of driving straight on) in place of the
    prediction metrics."""
    from ..lbc.system import LBCModule

    module = LBCModule.load(str(ckpt))
    card = _learned_card("lbc", module, ck, ckpt, run_dir, info, name)
    card["waypoint_metrics"] = _logged_test_metrics(run_dir)
    return _write(module, card, pt, card_path, out_dir, name)


def _export_wor(ck: dict, ckpt: Path, run_dir: Path, info: dict, pt: Path, card_path: Path, out_dir: Path,
                name: str) -> tuple[Path, Path]:
    """A World on Rails policy's weights and card: ``"system": "wor"``, the values it distilled
    and the validation split's last logged metrics (KL, best-action agreement, regret)."""
    from ..wor.policy import WORPolicyModule

    module = WORPolicyModule.load(str(ckpt))
    card = _learned_card("wor", module, ck, ckpt, run_dir, info, name, values=info.get("wor_values"),
                         values_digest=info.get("wor_values_digest"))
    card["policy_metrics"] = _logged_metrics(run_dir, "val/")
    return _write(module, card, pt, card_path, out_dir, name)


def _write(module, card: dict, pt: Path, card_path: Path, out_dir: Path, name: str) -> tuple[Path, Path]:
    sd = {k: v.detach().to(torch.float32).contiguous() for k, v in module.state_dict().items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save(sd, pt)
    if pt.stat().st_size > MAX_WEIGHTS_BYTES:
        pt.unlink()
        raise WeightsError(f"{name}: the state_dict takes more than {MAX_WEIGHTS_BYTES // 2**20} MB; ship a smaller model")
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    return pt, card_path


def screen_summary(source: Path, driver: str) -> dict:
    """Per scenario: episodes, collided, timed out, route completion and ``tick_ms`` p95 of
    ``driver`` in ``source``: an ``episodes.csv``, or an evaluation's directory holding one."""
    path = _episodes_csv(source)
    if not path.is_file():
        raise WeightsError(f"{path} does not exist: run `python -m observenet.evaluate suite=screen ...` first")
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r["driver"] == driver]
    if not rows:
        raise WeightsError(f"{path} holds no episode of driver {driver!r}")
    def num(r, key):
        try:
            return float(r.get(key) or "nan")
        except ValueError:
            return float("nan")

    out: dict[str, dict] = {}
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == scenario]
        ticks = [num(r, "tick_ms_p95") for r in mine]
        ticks = [t for t in ticks if t == t]
        out[scenario] = {"episodes": len(mine), "seeds": sorted(int(r["seed"]) for r in mine),
                         "collided": sum(r.get("end_reason") == "collision" for r in mine),
                         "timeout": sum(r.get("end_reason") == "timeout" for r in mine),
                         "completion_pct_mean": sum(num(r, "completion_pct") for r in mine) / len(mine),
                         "tick_ms_p95_max": max(ticks) if ticks else None}
    return {"driver": driver, "source": _shown_path(path), "scenarios": out}


def _episodes_csv(source: Path) -> Path:
    """``source`` itself when it is a CSV file's path, else ``<source>/episodes.csv``."""
    source = Path(source)
    return source if source.suffix == ".csv" else source / "episodes.csv"


def _shown_path(path: Path) -> str:
    """``path`` relative to the repository when it lies inside it (a committed CSV), else absolute."""
    path, repo = path.resolve(), PACKAGE_ROOT.parent
    return str(path.relative_to(repo)) if path.is_relative_to(repo) else str(path)


def record_screen(name: str, source: Path, driver: str = "observenet", commit: str | None = None) -> dict:
    """Writes the screen of ``driver`` in ``source`` into the card of ``name``, with the commit the
    evaluation ran at: ``commit``, else the one its directory's ``run_info.json`` records."""
    _, card_path = paths(name)
    card = json.loads(card_path.read_text())
    screen = screen_summary(source, driver)
    commit = commit or short_commit(read_run_info(_episodes_csv(source).parent).get("commit"))
    card["screen"] = screen | {"commit": commit}
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    return card["screen"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m observenet.weights", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="a table of the shipped models")
    e = sub.add_parser("export", help="a Lightning checkpoint -> <name>.pt + <name>.json")
    e.add_argument("ckpt", type=Path)
    e.add_argument("--name", required=True)
    e.add_argument("--force", action="store_true", help="overwrite an existing model of that name")
    e.add_argument("--data-dir", type=Path, default=None, help="compute test metrics here when the run has none")
    e.add_argument("--out-dir", type=Path, default=WEIGHTS_DIR)
    s = sub.add_parser("screen", help="record a closed-loop screen in a card")
    s.add_argument("name")
    s.add_argument("source", type=Path, help="an evaluation's out_dir, or an episodes.csv")
    s.add_argument("--driver", default="observenet")
    s.add_argument("--commit", default=None, help="the commit the episodes ran at (default: the out_dir's run_info.json)")
    args = p.parse_args(argv)
    try:
        if args.cmd == "list":
            print(list_table())
        elif args.cmd == "export":
            pt, card = export(args.ckpt, args.name, force=args.force, data_dir=args.data_dir, out_dir=args.out_dir)
            print(f"wrote {pt} ({pt.stat().st_size / 1024:.0f} KiB) and {card}")
        else:
            print(json.dumps(record_screen(args.name, args.source, args.driver, args.commit), indent=1))
    except (WeightsError, FileNotFoundError) as exc:
        print(f"observenet.weights: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
