"""World on Rails' action values for a dataset's windows: the ``values`` stage.

For each window of a seeded subset of a format-2 dataset's train and val splits, the backup
(``observenet.wor.values.bellman_backup``) runs on what the privileged layer logged, the world
on rails:

    vehicles  every other vehicle's full footprint at the anchor t and at each of the backup's
              ``steps`` frames after it (``WindowDataset.logged_scene``), rasterised in the ego
              frame at t: the logged future, which the ego's actions cannot change
    road      the episode's road outlines, rasterised in that frame
    route     the reference route around the ego (``observenet.drivers.path_in_ego_frame``)
    speeds    the ego's logged speed at t, and the reference speed: ``ValuesConfig.ref_speed_mps``
              or the episode's recorded ``ego_speed_mps`` (every scenario draws it)

and keeps ``q_ego`` (A,), the values of the actions at the ego's own state: the distilled
policy's targets (``observenet.wor.policy``). The backup's frame step is the windows' frame
spacing (``BackupConfig.dt_s == frame_dt_s``).

The cache, ``<out_dir>`` (default ``<cache_root()>/wor/values/<digest>``, the digest of the
dataset's generation digest, the ``BackupConfig``, the ``ValuesConfig``, the ego parameters,
the grid, the windows' history and spacing and the split seed), holds ``meta.json`` (the
settings, the actions, the subset), one ``shard_NNNNN.npz`` per ``shard_samples`` samples
(``ValuesShard``'s arrays; written whole under a temporary name, so a shard that exists is
complete) and, once every shard is there, ``report.json`` with the cost per sample. A killed run
resumes at the first missing shard; the same command again returns the report.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, need
from .config import BackupConfig, ValuesConfig

SPLITS = ("train", "val")  # split code 0, 1 in the cache
META_FILE, REPORT_FILE = "meta.json", "report.json"
REF_SPEED_KEY = "ego_speed_mps"  # the episode info key of the scenario's reference speed


@dataclass(frozen=True)
class RailsSample:
    """One window's backup inputs, in the ego frame at its anchor: vehicles (T + 1, H, W) uint8
    logged footprints at t, t + dt_s, ...; road (H, W) uint8; route_xy_m (P, 2); ego_speed_mps
    the logged speed at t (>= 0); ref_speed_mps the reward's reference speed."""

    vehicles: np.ndarray
    road: np.ndarray
    route_xy_m: np.ndarray
    ego_speed_mps: float
    ref_speed_mps: float


def rails_sample(windows, item: int, steps: int, ref_speed_mps: float | None = None) -> RailsSample:
    """The ``RailsSample`` of window ``item`` of the ``WindowDataset`` ``windows`` (opened
    ``with_privileged`` and ``steps`` frames of horizon or more)."""
    from sim_pybullet.route import Route
    from sim_pybullet.state import EgoState

    from ..data.privileged import box_corners
    from ..drivers import path_in_ego_frame
    from ..perception import rasterise_footprints

    scene = windows.logged_scene(item, np.arange(steps + 1))
    grid, pose = windows.grid, scene.pose
    vehicles = np.stack([rasterise_footprints(box_corners(f[np.all(np.isfinite(f), 1)], scene.body), pose, grid)
                         for f in scene.agents])
    road = rasterise_footprints(scene.roads, pose, grid)
    x, y, v, phi = (float(c) for c in scene.ego)
    route = path_in_ego_frame(Route(scene.route_xy_m), EgoState(x, y, v, phi))
    ref = ref_speed_mps if ref_speed_mps is not None else scene.episode.get("info", {}).get(REF_SPEED_KEY)
    if ref is None:
        raise ConfigError(f"values.ref_speed_mps=None: episode {scene.episode.get('scenario')} seed "
                          f"{scene.episode.get('seed')} records no {REF_SPEED_KEY}; give values.ref_speed_mps=<m/s>")
    return RailsSample(vehicles, road, route, max(v, 0.0), float(ref))


@dataclass(frozen=True)
class ValuesShard:
    """One cache shard's samples (n of them): split (n,) int8 (index into ``SPLITS``); item (n,)
    the window's index in its split's ``WindowDataset``; key (n, 3) that window's ``index`` row
    (shard, tick, episode), to check it is the same window; q (n, A) float32 ``q_ego``;
    ego_alive (n,) bool; ego_speed_mps, ref_speed_mps (n,) float32; inputs_s, backup_s: the
    shard's wall time reading and rasterising the inputs, and in the backups."""

    split: np.ndarray
    item: np.ndarray
    key: np.ndarray
    q: np.ndarray
    ego_alive: np.ndarray
    ego_speed_mps: np.ndarray
    ref_speed_mps: np.ndarray
    inputs_s: float
    backup_s: float

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.stem + ".partial.npz")
        np.savez(tmp, **{k: np.asarray(v) for k, v in asdict(self).items()})
        os.replace(tmp, path)

    @staticmethod
    def load(path: Path) -> "ValuesShard":
        with np.load(path) as z:
            return ValuesShard(**{k: (float(z[k]) if z[k].ndim == 0 else z[k]) for k in z.files})


def subset(n_windows: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(min(n, n_windows),) sorted window indices drawn without replacement."""
    return np.sort(rng.choice(n_windows, size=min(n, n_windows), replace=False)).astype(np.int64)


def values_of(windows, items: np.ndarray, steps: int, model, config: BackupConfig, ref_speed_mps: float | None,
              split_code: int, progress=None) -> ValuesShard:
    """The ``ValuesShard`` of ``items`` of ``windows``; ``progress`` a tqdm bar to advance."""
    import torch

    from .values import bellman_backup

    n, a = len(items), len(config.actions())
    q = np.zeros((n, a), np.float32)
    alive = np.zeros(n, bool)
    speeds = np.zeros((n, 2), np.float32)
    inputs_s = backup_s = 0.0
    for i, item in enumerate(items):  # the backup is vectorised over each sample's state grid
        t0 = time.perf_counter()
        s = rails_sample(windows, int(item), steps, ref_speed_mps)
        t1 = time.perf_counter()
        with torch.no_grad():
            res = bellman_backup(s.vehicles, s.road, s.route_xy_m, s.ref_speed_mps, s.ego_speed_mps, model,
                                 windows.grid, config)
        backup_s += time.perf_counter() - t1
        inputs_s += t1 - t0
        q[i], alive[i], speeds[i] = res.q_ego.numpy(), res.diagnostics.ego_alive, (s.ego_speed_mps, s.ref_speed_mps)
        if progress is not None:
            progress.update(1)
    return ValuesShard(split=np.full(n, split_code, np.int8), item=np.asarray(items, np.int64),
                       key=np.asarray(windows.index[items], np.int64).reshape(n, 3), q=q, ego_alive=alive,
                       ego_speed_mps=speeds[:, 0], ref_speed_mps=speeds[:, 1], inputs_s=inputs_s, backup_s=backup_s)


def _dataset_digest(data_dir: Path) -> str:
    """The dataset's generation digest (its spec.json), else a digest of its meta.json."""
    from ..training import _spec_digest

    return _spec_digest(data_dir) or hashlib.sha256((data_dir / "meta.json").read_bytes()).hexdigest()[:12]


def values_digest(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def open_windows(data: dict, *, tau_i: int, frame_dt_s: float, steps: int, with_privileged: bool):
    """The train and val ``WindowDataset`` of the dataset ``data`` (a ``DataConfig`` dict;
    generated when missing, as the other trainings do) with ``steps`` frames of horizon, and the
    DataModule (its ``data_dir``)."""
    from ..data.datamodule import ObserveNetDataModule
    from ..training import _generation_spec

    dm = ObserveNetDataModule(spec=_generation_spec(data), data_dir=data["data_dir"], tau_i=tau_i,
                              horizon_s=steps * frame_dt_s, frame_dt_s=frame_dt_s, split_seed=data["split_seed"],
                              generate_workers=data["generate_workers"], with_privileged=with_privileged)
    dm.prepare_data()
    dm.setup()
    return dm.splits, dm


def run_values(data: dict, backup: BackupConfig, values: ValuesConfig, *, tau_i: int, frame_dt_s: float,
               ego_params: str | None = None, out_dir: str | Path | None = None,
               progress: bool = True) -> dict[str, Any]:
    """The ``values`` stage (module docstring); returns the report (also ``<out_dir>/report.json``)."""
    import torch
    from tqdm import tqdm

    from ..data.generate import cache_root
    from .ego_model import EgoModel, EgoParams
    from .training import load_ego_params

    need(abs(backup.dt_s - frame_dt_s) < 1e-9, "backup.dt_s", backup.dt_s,
         f"must equal frame_dt_s={frame_dt_s} (the logged footprints are frame_dt_s apart)")
    params = EgoParams.nominal() if ego_params is None else load_ego_params(ego_params)
    splits, dm = open_windows(data, tau_i=tau_i, frame_dt_s=frame_dt_s, steps=values.steps, with_privileged=True)
    grid = splits["train"].grid
    settings = {"dataset": _dataset_digest(dm.data_dir), "backup": asdict(backup), "values": asdict(values),
                "ego_params": params.to_dict(), "grid": asdict(grid), "tau_i": tau_i, "frame_dt_s": frame_dt_s,
                "split_seed": data["split_seed"]}
    digest = values_digest(settings)
    out = Path(out_dir) if out_dir is not None else cache_root() / "wor" / "values" / digest
    if (out / REPORT_FILE).exists():
        done = json.loads((out / REPORT_FILE).read_text())
        if done.get("digest") == digest:
            return {**done, "out_dir": str(out), "cached": True}
    if (out / META_FILE).exists() and json.loads((out / META_FILE).read_text()).get("digest") != digest:
        raise ConfigError(f"values_dir={str(out)!r}: holds the values of other settings ({out / META_FILE}); "
                          f"choose another directory or delete it")
    rng = np.random.default_rng(values.seed)
    chosen = [(code, subset(len(splits[name]), n, rng))
              for code, (name, n) in enumerate(zip(SPLITS, (values.train_samples, values.val_samples)))]
    flat = [(code, item) for code, items in chosen for item in items]
    n_shards = -(-len(flat) // values.shard_samples)
    out.mkdir(parents=True, exist_ok=True)
    actions = backup.actions()
    _write_json(out / META_FILE, {"digest": digest, "settings": settings, "data_dir": str(dm.data_dir),
                                  "actions": actions.tolist(), "samples": {n: int(len(i)) for n, (_, i) in
                                                                           zip(SPLITS, chosen)}, "shards": n_shards})
    if values.torch_threads is not None:
        torch.set_num_threads(values.torch_threads)
    model = EgoModel(params).eval()
    todo = [k for k in range(n_shards) if not (out / shard_file(k)).exists()]
    bar = tqdm(total=len(flat), initial=len(flat) - sum(len(_shard_rows(flat, k, values.shard_samples)) for k in todo),
               desc="wor values", unit="sample", disable=not progress)
    for k in todo:
        rows = _shard_rows(flat, k, values.shard_samples)
        parts = []
        for code in sorted({c for c, _ in rows}):  # a shard may straddle the train / val boundary
            items = np.array([i for c, i in rows if c == code], np.int64)
            parts.append(values_of(splits[SPLITS[code]], items, values.steps, model, backup, values.ref_speed_mps,
                                   code, bar))
        _concat(parts).save(out / shard_file(k))
    bar.close()
    logged = load_values(out)
    n = len(logged.q)
    best = logged.q.argmax(1)
    report = {"digest": digest, "settings": settings, "samples": n, "actions": actions.tolist(),
              "cost_s_per_sample": (logged.inputs_s + logged.backup_s) / n,
              "backup_s_per_sample": logged.backup_s / n, "inputs_s_per_sample": logged.inputs_s / n,
              "total_s": logged.inputs_s + logged.backup_s, "ego_alive_fraction": float(logged.ego_alive.mean()),
              "brake_best_fraction": float(np.mean(actions[best, 1] == 0.0)),
              "straight_best_fraction": float(np.mean(actions[best, 0] == 0.0))}
    _write_json(out / REPORT_FILE, report)  # last: its presence marks the stage done
    return {**report, "out_dir": str(out), "cached": False}


def shard_file(k: int) -> str:
    return f"shard_{k:05d}.npz"


def _shard_rows(flat: list, k: int, size: int) -> list:
    return flat[k * size:(k + 1) * size]


def _concat(parts: list[ValuesShard]) -> ValuesShard:
    arrays = {k: np.concatenate([getattr(p, k) for p in parts]) for k in
              ("split", "item", "key", "q", "ego_alive", "ego_speed_mps", "ref_speed_mps")}
    return ValuesShard(**arrays, inputs_s=sum(p.inputs_s for p in parts), backup_s=sum(p.backup_s for p in parts))


@dataclass(frozen=True)
class LoggedValues(ValuesShard):
    """A finished values cache (``load_values``): every shard's arrays joined (``ValuesShard``'s
    fields, N samples), actions (A, 2) ``[steer_cmd, target_speed_mps]``, and meta.json."""

    actions: np.ndarray
    meta: dict

    def of_split(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(items, keys, q) of the split ``name``."""
        m = self.split == SPLITS.index(name)
        return self.item[m], self.key[m], self.q[m]


def load_values(path: str | Path) -> LoggedValues:
    """The values cache at ``path``; FileNotFoundError naming what is missing."""
    out = Path(path)
    if not (out / META_FILE).is_file():
        raise FileNotFoundError(f"{out / META_FILE}: no such file (python -m observenet.wor.train stage=values "
                                f"writes the values cache)")
    meta = json.loads((out / META_FILE).read_text())
    missing = [shard_file(k) for k in range(meta["shards"]) if not (out / shard_file(k)).is_file()]
    if missing:
        raise FileNotFoundError(f"{out}: {len(missing)} of {meta['shards']} shards missing (first {missing[0]}); "
                                f"run the values stage again to finish them")
    joined = _concat([ValuesShard.load(out / shard_file(k)) for k in range(meta["shards"])])
    return LoggedValues(**asdict(joined), actions=np.asarray(meta["actions"], np.float64), meta=meta)


def compare_backups(windows, items: np.ndarray, steps: int, model, fine: BackupConfig, coarse: BackupConfig,
                    ref_speed_mps: float | None = None) -> dict[str, Any]:
    """What ``coarse`` loses against ``fine`` (the same actions) on ``items`` of ``windows``:
    the share of samples whose best action is the same, the mean |max Q_fine - max Q_coarse|,
    the mean over samples and actions of |Q_fine - Q_coarse|, the regret (the mean over samples of
    max Q_fine - Q_fine at coarse's best action), and each setting's cost per sample."""
    if not np.array_equal(fine.actions(), coarse.actions()):
        raise ValueError("compare_backups: the two settings must have the same actions")
    f = values_of(windows, items, steps, model, fine, ref_speed_mps, 0)
    c = values_of(windows, items, steps, model, coarse, ref_speed_mps, 0)
    bf, bc = f.q.argmax(1), c.q.argmax(1)
    rows = np.arange(len(items))
    return {"samples": int(len(items)), "same_best_share": float(np.mean(bf == bc)),
            "value_abs_diff": float(np.mean(np.abs(f.q.max(1) - c.q.max(1)))),
            "q_abs_diff": float(np.mean(np.abs(f.q - c.q))),
            "regret": float(np.mean(f.q[rows, bf] - f.q[rows, bc])),
            "fine_s_per_sample": (f.inputs_s + f.backup_s) / len(items),
            "coarse_s_per_sample": (c.inputs_s + c.backup_s) / len(items)}


def _overrides(pairs: list[str], base: BackupConfig) -> BackupConfig:
    """``base`` with ``key=value`` fields replaced (values parsed as YAML: numbers, lists)."""
    from dataclasses import replace

    import yaml

    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        need(bool(sep) and hasattr(base, key), "backup override", pair, "key=value with a BackupConfig field")
        v = yaml.safe_load(value)
        out[key] = tuple(v) if isinstance(v, list) else v
    return replace(base, **out)


def main(argv: list[str] | None = None) -> int:
    """``python -m observenet.wor.labels <data_dir> [--samples N] [--coarse k=v ...] [--fine k=v ...]``:
    ``compare_backups`` on N seeded windows of the dataset's train split, the fine setting
    ``DRIVER_BACKUP`` with ``--fine``'s fields, the coarse one that with ``--coarse``'s."""
    import argparse

    import torch

    from .config import DRIVER_BACKUP, DRIVER_STEPS
    from .ego_model import EgoModel, EgoParams
    from .training import load_ego_params

    ap = argparse.ArgumentParser(prog="python -m observenet.wor.labels", description=main.__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=DRIVER_STEPS)
    ap.add_argument("--fine", nargs="*", default=[])
    ap.add_argument("--coarse", nargs="*", default=["stride=2"])
    ap.add_argument("--ego-params", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from ..config import DataConfig

    data = {**asdict(DataConfig()), "data_dir": args.data_dir}
    splits, _ = open_windows(data, tau_i=5, frame_dt_s=DRIVER_BACKUP.dt_s, steps=args.steps, with_privileged=True)
    fine = _overrides(args.fine, DRIVER_BACKUP)
    coarse = _overrides(args.coarse, fine)
    items = subset(len(splits["train"]), args.samples, np.random.default_rng(args.seed))
    model = EgoModel(EgoParams.nominal() if args.ego_params is None else load_ego_params(args.ego_params))
    out = compare_backups(splits["train"], items, args.steps, model, fine, coarse)
    print(json.dumps({"fine": args.fine, "coarse": args.coarse, **out}, indent=1))
    return 0


__all__ = ["LoggedValues", "RailsSample", "SPLITS", "ValuesShard", "compare_backups", "load_values", "open_windows",
           "rails_sample", "run_values", "subset", "values_digest", "values_of"]


if __name__ == "__main__":
    raise SystemExit(main())
