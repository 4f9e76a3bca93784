"""The closed-loop evaluation: every driver on the same scenarios and seeds, one row per episode.

``evaluate(EvalSpec(...))`` is what ``python -m observenet.evaluate`` and the
``ClosedLoopEvaluation`` Lightning callback call. For each (scenario, seed, driver) it builds the
scenario, wraps the driver (and, with ``video=True``, an ``EpisodeVideo``), runs
``sim_pybullet.runner.run_episode``, and writes

  out_dir/episodes.csv                 one row per episode, appended as each finishes (the
                                       metrics of ``observenet.eval.metrics``); a re-run skips the
                                       (scenario, seed, driver) rows already there
  out_dir/series/<stem>.npz            the per-tick series (Fig. 8), traces (top-view plot) and
                                       the driver's own per-tick values (``DriverStats.ticks``:
                                       the pass decision's phase and view)
  out_dir/videos/<stem>.mp4            with video=True
  out_dir/results.csv, results.md, outcomes.png, fig8_<scenario>.png, trajectories_<scenario>.png  (report)

An exception while building or running one episode is recorded in its row (``error``, the
traceback in ``<stem>.error.txt``) and the evaluation goes on. Episodes run in ``workers``
processes (spawned: PyBullet and torch do not survive a fork well); each process loads the
checkpoint once and starts with ``cores // workers`` OpenCV and torch threads (``observenet.cores``;
the network's predictor then sets torch's to its ``torch_threads``).

Memory: after each episode ``release_memory`` calls ``malloc_trim(0)`` (on glibc). Every
episode's world, lidar casts and arrays are freed, but glibc keeps the freed pages of its
heap, so without the trim the RSS climbs with the largest episodes seen
(measured over 30 episodes of 20 ticks, DWA and the oracle: 407 -> 451 MB, all of it free heap;
with the trim 374 -> 378 MB, and the same metrics). ``rss_mb`` is measured after the trim.
"""

from __future__ import annotations

import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from observenet import registry
from observenet.cores import limit_threads, threads_per_worker
from observenet.malloc import malloc_trim as _malloc_trim
from observenet.precision import PREDICT_BACKENDS, PREDICT_PRECISIONS
from sim_pybullet.rollout import EpisodeCsv, episode_stem

# The drivers the evaluation can build (``observenet.registry``), those that need a trained
# ObserveNet, and those without weights of their own that take a checkpoint's horizon, history
# and grid when given one.
DRIVERS = registry.names()
LEARNED_DRIVERS = registry.needing_model()
REFERENCE_DRIVERS = registry.taking_model_spec()
CSV_COLUMNS_LEAD = ("scenario", "seed", "driver")
# model: the ckpt (shipped name or path) whose weights, or horizon and grid, the driver used
CSV_COLUMNS_TAIL = ("end_reason", "duration_s", "wall_s", "rss_mb", "model", "video", "error")


class EvalConfigError(ValueError):
    """A bad evaluation setting; the message names the key, the value and what is allowed."""


@dataclass(frozen=True)
class EvalSpec:
    """What to evaluate. ``ckpt`` (a Lightning checkpoint of ``ObserveNetModule``) is needed only
    for the learned drivers; ``module`` passes one already in memory instead (in-process runs,
    ``workers=1``, e.g. the training callback). ``max_ticks`` cuts episodes short (tests)."""

    scenarios: tuple[str, ...]
    drivers: tuple[str, ...] = ("dwa", "observenet")
    seeds: int = 20
    first_seed: int = 0
    out_dir: str = "outputs/evaluate"
    ckpt: str | None = None
    workers: int = 1
    video: bool = False
    max_ticks: int | None = None
    lidar_noise_std_m: float = 0.02  # m, as in the dataset
    oracle_horizon_s: float | None = None  # the oracles' and const_vel's; None: the checkpoint's horizon, else 5 s
    scenario_params: dict[str, Any] = field(default_factory=dict)  # builder keyword overrides
    # False: NMPC solves bounded by their iteration count only, so a loaded machine cannot
    # change the metrics (IPOPT's time limit turns a slow solve into a fallback); True: also by
    # NMPCConfig.max_solve_time_s of wall and CPU time, as a car's controller would be.
    real_time: bool = False
    predict_precision: str = "32"  # "bf16": ObserveNetModule.predict under a bfloat16 autocast
    predict_prior_flow: str | None = None  # None: the checkpoint's motion-prior flow (const_vel: its flow, else farneback); else one of motion.FLOWS
    predict_prior_gap_s: float | None = None  # None: the checkpoint's (const_vel: its model's); else the prior's flow over this gap
    predict_backend: str = "torch"  # "onnxruntime": ObserveNetModule.predict's ONNX Runtime forward (float32)
    # TemporalConfig fields for every driver that plans with the temporal planner (all but dwa,
    # next_state_only and reference), e.g. {"offset_slow_fraction": 0.7}; {}: its defaults
    temporal: dict[str, Any] = field(default_factory=dict)
    # NMPCConfig fields for every driver's NMPC (the same tracking controller behind all of
    # them), e.g. {"w_jerk_per_mps3_2": 0.2}; {}: its defaults
    nmpc: dict[str, Any] = field(default_factory=dict)
    ckpt_lbc: str | None = None  # LBC's student (lbc, lbc_pid); None: the shipped registry.LBC_STUDENT
    ckpt_lbc_teacher: str | None = None  # LBC's teacher (lbc_teacher); None: the shipped registry.LBC_TEACHER
    ckpt_wor: str | None = None  # World on Rails' distilled policy (wor); None: the shipped registry.WOR_POLICY
    wor_ego_params: str | None = None  # wor_values' fitted ego_params.json (or its directory); None: nominal eq. 2
    module: Any = None

    def check(self, *, need_model: bool = True) -> None:
        """Every value, before any episode; ``need_model=False`` skips the checkpoint check (the
        training callback checks its settings before the model exists)."""
        from sim_pybullet.scenarios import SCENARIOS
        from sim_pybullet.scenarios import town

        def need(ok: bool, key: str, value, allowed: str) -> None:
            if not ok:
                raise EvalConfigError(f"{key}={value!r}: {allowed}")

        routes = town.names()
        bad = [s for s in self.scenarios if s not in SCENARIOS and s not in routes]
        need(bool(self.scenarios) and not bad, "scenario", list(self.scenarios),
             f"choose 'all' or one of {', '.join(SCENARIOS)}; or 'town' (suite=town), or a town route "
             f"{routes[0]} ... {routes[-1]} ({town.ROUTES_FILE})")
        bad = [d for d in self.drivers if d not in DRIVERS]
        need(bool(self.drivers) and not bad, "drivers", list(self.drivers), f"choose from {', '.join(DRIVERS)}")
        need(len(set(self.drivers)) == len(self.drivers), "drivers", list(self.drivers), "each driver once")
        if any(is_town(s) for s in self.scenarios):
            blind = [d for d in self.drivers if registry.DRIVERS[d].reads_traffic_plans]
            need(not blind, "drivers", list(self.drivers),
                 f"driver {blind[0] if blind else ''!r} cannot run in the town: it reads the traffic's scripted "
                 f"future (planned_xy), which the town's cars lack; drop {', '.join(blind)} from the town suite")
            need(not self.scenario_params, "scenario.params", self.scenario_params,
                 "the town routes take no builder overrides (their town and routes are conf/town/routes.yaml's)")
        need(isinstance(self.seeds, int) and self.seeds >= 1, "seeds", self.seeds, "an integer >= 1")
        need(isinstance(self.first_seed, int) and self.first_seed >= 0, "first_seed", self.first_seed, "an integer >= 0")
        need(isinstance(self.workers, int) and self.workers >= 1, "workers", self.workers, "an integer >= 1")
        need(self.max_ticks is None or self.max_ticks >= 1, "max_ticks", self.max_ticks, "null or >= 1")
        need(self.lidar_noise_std_m >= 0, "lidar_noise_std_m", self.lidar_noise_std_m, "must be >= 0 m")
        need(self.oracle_horizon_s is None or self.oracle_horizon_s > 0, "oracle_horizon_s",
             self.oracle_horizon_s, "null or > 0 s")
        need(self.predict_precision in PREDICT_PRECISIONS, "predict_precision", self.predict_precision,
             f"choose from {', '.join(PREDICT_PRECISIONS)}")
        need(self.predict_backend in PREDICT_BACKENDS, "predict_backend", self.predict_backend,
             f"choose from {', '.join(PREDICT_BACKENDS)}")
        need(self.predict_backend == "torch" or self.predict_precision == "32", "predict_backend",
             self.predict_backend, f"runs float32 only: predict_precision=32 (got {self.predict_precision!r})")
        from ..perception.motion import FLOWS

        need(self.predict_prior_flow is None or self.predict_prior_flow in FLOWS, "predict_prior_flow",
             self.predict_prior_flow, f"null (the checkpoint's) or one of {', '.join(FLOWS)}")
        if self.predict_prior_gap_s is not None:
            from ..data.dataset import prior_gap_ticks
            try:
                prior_gap_ticks(self.predict_prior_gap_s, 0.5 if self.module is None else
                                float(self.module.hparams.frame_dt_s))
            except (ValueError, TypeError):
                need(False, "predict_prior_gap_s", self.predict_prior_gap_s,
                     "null (the checkpoint's) or a multiple of the 0.1 s tick shorter than the model's frame_dt_s")
        temporal_config(self.temporal)
        nmpc_config(self.nmpc)
        learned = [d for d in self.drivers if d in LEARNED_DRIVERS]
        if learned and self.module is None and need_model:
            from .. import weights

            need(self.ckpt is not None, "ckpt", self.ckpt,
                 f"drivers {learned} need a trained checkpoint: ckpt=<run dir>/checkpoints/last.ckpt "
                 f"or a shipped name (or evaluate drivers=[dwa,oracle] without one)")
            need(Path(self.ckpt).is_file() or weights.looks_like_name(self.ckpt), "ckpt", self.ckpt, "no such file")
        uses_ckpt = learned or set(REFERENCE_DRIVERS) & set(self.drivers)
        if self.ckpt is not None and self.module is None and need_model and uses_ckpt:
            # a corrupt or truncated file fails here, not as an error row in every episode
            from observenet.model.system import CheckpointMismatch, read_checkpoint_hparams
            try:
                read_checkpoint_hparams(self.ckpt)
            except (CheckpointMismatch, FileNotFoundError) as exc:
                raise EvalConfigError(f"ckpt={self.ckpt!r}: {exc}") from exc
        need(self.module is None or self.workers == 1, "workers", self.workers,
             "an in-memory module runs in this process: workers=1 (or pass ckpt=)")
        for key in dict.fromkeys(registry.DRIVERS[d].own_model for d in self.drivers if registry.DRIVERS[d].own_model):
            path = registry.own_model_ckpt(key, getattr(self, key))
            from .. import weights

            need(Path(path).is_file() or (weights.looks_like_name(path) and path in weights.shipped()), key, path,
                 f"no such checkpoint or shipped model (shipped: {', '.join(weights.shipped())}; train one with "
                 f"{registry.OWN_MODEL_TRAINING[key]})")
        if self.wor_ego_params is not None:  # a bad file fails here, not as an error row in every episode
            from observenet.wor.training import load_ego_params
            try:
                load_ego_params(self.wor_ego_params)
            except (FileNotFoundError, ValueError) as exc:
                raise EvalConfigError(f"wor_ego_params={self.wor_ego_params!r}: {exc}") from exc


def with_default_model(spec: EvalSpec, log=print) -> EvalSpec:
    """``spec`` with ``ckpt`` set to the default shipped model when a learned driver is asked
    for without ``ckpt`` or ``module``; says so through ``log``."""
    learned = [d for d in spec.drivers if d in LEARNED_DRIVERS]
    if not learned or spec.ckpt is not None or spec.module is not None:
        return spec
    from .. import weights

    if weights.DEFAULT_MODEL not in weights.shipped():
        return spec  # check() then names the missing ckpt
    pt, _ = weights.paths(weights.DEFAULT_MODEL)
    log(f"evaluate: no ckpt= given; drivers {learned} use the shipped model {weights.DEFAULT_MODEL} ({pt})")
    return replace(spec, ckpt=weights.DEFAULT_MODEL)


def _config_from(cls, prefix: str, overrides: dict[str, Any]):
    """``cls(**overrides)``, an unknown field or a bad value as an ``EvalConfigError`` naming
    ``<prefix>.<field>``."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise EvalConfigError(f"{prefix}.{unknown[0]}={overrides[unknown[0]]!r}: not a field of {cls.__name__}; "
                              f"choose from {', '.join(sorted(known))}")
    for key, value in overrides.items():  # one at a time, so that the message names the key
        try:
            cls(**{key: value})
        except (TypeError, ValueError) as exc:
            raise EvalConfigError(f"{prefix}.{key}={value!r}: {exc}") from exc
    return cls(**overrides)


def temporal_config(overrides: dict[str, Any]):
    """``TemporalConfig(**overrides)``; a bad key or value fails naming ``temporal.<field>``."""
    from observenet.planning import TemporalConfig

    return _config_from(TemporalConfig, "temporal", overrides)


def nmpc_config(overrides: dict[str, Any]):
    """``NMPCConfig(**overrides)``; a bad key or value fails naming ``nmpc.<field>``."""
    from observenet.control import NMPCConfig

    return _config_from(NMPCConfig, "nmpc", overrides)


def _episodes(spec: EvalSpec) -> list[tuple[str, int, str]]:
    return [(s, seed, d) for s in spec.scenarios for seed in range(spec.first_seed, spec.first_seed + spec.seeds)
            for d in spec.drivers]


@lru_cache(maxsize=2)  # per process: each worker loads the checkpoint once
def _load_module(ckpt: str):
    from observenet.model import ObserveNetModule

    module = ObserveNetModule.load(ckpt)
    module.eval()
    return module


def make_driver(name: str, module=None, *, oracle_horizon_s: float | None = None, real_time: bool = False,
                predict_precision: str = "32", predict_prior_flow: str | None = None,
                predict_prior_gap_s: float | None = None,
                predict_backend: str = "torch", temporal: dict[str, Any] | None = None,
                nmpc: dict[str, Any] | None = None, ckpt_lbc: str | None = None,
                ckpt_lbc_teacher: str | None = None, ckpt_wor: str | None = None, wor_ego_params: str | None = None):
    """A fresh driver by registry name (``observenet.registry``); ``module`` is the trained
    ObserveNetModule (its grid, history and frame spacing set the drivers' own); ``real_time``,
    ``predict_precision``, ``predict_prior_flow``, ``predict_backend``, ``temporal`` and ``nmpc``: see
    ``EvalSpec`` (``oracle_horizon_s`` is its name for ``DriverOptions.horizon_s``)."""
    options = registry.DriverOptions(real_time=real_time, horizon_s=oracle_horizon_s,
                                     predict_precision=predict_precision, predict_prior_flow=predict_prior_flow,
                                     predict_prior_gap_s=predict_prior_gap_s, predict_backend=predict_backend,
                                     temporal=temporal_config(temporal) if temporal else None,
                                     nmpc=nmpc_config(nmpc) if nmpc else None,
                                     ckpt_lbc=ckpt_lbc, ckpt_lbc_teacher=ckpt_lbc_teacher, ckpt_wor=ckpt_wor,
                                     wor_ego_params=wor_ego_params)
    try:
        return registry.build(name, module, options)
    except registry.DriverError as exc:
        raise EvalConfigError(str(exc)) from exc


def is_town(scenario: str) -> bool:
    """Whether ``scenario`` names a town route (``town_r07``): ``sim_pybullet.scenarios.town.is_town``."""
    from sim_pybullet.scenarios import town

    return town.is_town(scenario)


def _episode_seed_rng(scenario: str, seed: int) -> np.random.Generator:
    # The lidar noise depends on the episode, not on the driver or the worker: every driver
    # sees the same noise stream for the same (scenario, seed). A town route's stream is
    # [seed, 30, the route's index in conf/town/routes.yaml, 7]; its traffic is
    # scenarios.town.build(route, seed)'s, so repeat k of a route is (route, seed=first_seed + k).
    if is_town(scenario):
        from sim_pybullet.scenarios import town

        return np.random.default_rng([seed, 30, town.names().index(scenario), 7])
    from sim_pybullet.scenarios import SCENARIOS

    return np.random.default_rng([seed, list(SCENARIOS).index(scenario), 7])


def run_one(scenario_name: str, seed: int, driver_name: str, spec: EvalSpec) -> dict[str, Any]:
    """One episode -> its CSV row (metrics, or an ``error``); writes its series npz (and video)."""
    from observenet.data.generate import perception_ray_region
    from observenet.perception import PerceptionConfig
    from sim_pybullet import scenarios
    from sim_pybullet.lidar import LidarConfig
    from sim_pybullet.runner import run_episode

    from .metrics import episode_metrics, series, town_metrics

    out = Path(spec.out_dir)
    stem = episode_stem(scenario_name, driver_name, seed)
    row: dict[str, Any] = {"scenario": scenario_name, "seed": seed, "driver": driver_name}
    t0 = time.perf_counter()
    errors: list[str] = []
    try:
        module = spec.module
        if module is None and driver_name in LEARNED_DRIVERS + REFERENCE_DRIVERS and spec.ckpt:
            module = _load_module(str(spec.ckpt))
            row["model"] = str(spec.ckpt)
        driver = make_driver(driver_name, module, oracle_horizon_s=spec.oracle_horizon_s, real_time=spec.real_time,
                             predict_precision=spec.predict_precision, predict_prior_flow=spec.predict_prior_flow,
                             predict_prior_gap_s=spec.predict_prior_gap_s,
                             predict_backend=spec.predict_backend, temporal=spec.temporal, nmpc=spec.nmpc,
                             ckpt_lbc=spec.ckpt_lbc, ckpt_lbc_teacher=spec.ckpt_lbc_teacher, ckpt_wor=spec.ckpt_wor,
                             wor_ego_params=spec.wor_ego_params)
        own = registry.DRIVERS[driver_name].own_model
        if own:
            row["model"] = registry.own_model_ckpt(own, getattr(spec, own))
        lidar = LidarConfig(range_noise_std_m=spec.lidar_noise_std_m,
                            region=perception_ray_region(PerceptionConfig()))
        video = None
        if spec.video:
            from .video import EpisodeVideo

            (out / "videos").mkdir(parents=True, exist_ok=True)
            video = EpisodeVideo(driver, out / "videos" / f"{stem}.mp4", driver.grid)
        if is_town(scenario_name):
            from sim_pybullet.scenarios import town

            built = town.build(scenario_name, seed)
        else:
            built = scenarios.build(scenario_name, seed, **spec.scenario_params)
        with built as sc:
            try:
                log = run_episode(sc, video or driver, lidar_config=lidar,
                                  lidar_rng=_episode_seed_rng(scenario_name, seed), max_ticks=spec.max_ticks)
            finally:
                if video is not None:
                    video.close()
                    row["video"] = f"videos/{stem}.mp4"
        stats = driver.stats.summary() if hasattr(driver, "stats") else {}
        ticks = driver.stats.tick_series() if hasattr(driver, "stats") else {}
        row.update(episode_metrics(log, stats))
        if sc.monitor is not None:  # the town's infractions and driving score
            row.update(town_metrics(log))
        # the driver's own tick time: the runner's includes a video frame's rendering
        row.update({k: stats[k] for k in ("tick_ms_median", "tick_ms_p95") if k in stats})
        row.update(end_reason=log.end_reason, duration_s=round(log.duration_s, 2))
        if log.error:
            errors.append(log.error)
        s = series(log)
        arrays = log.arrays()
        (out / "series").mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "series" / f"{stem}.npz", t_s=arrays["t_s"], ego=arrays["ego"],
                            agents=arrays["agents"], route_xy=log.route_xy, **s,
                            **{k: v for k, v in ticks.items() if len(v) == len(arrays["t_s"])})
    except Exception as exc:  # noqa: BLE001 - recorded in the row; the evaluation goes on
        errors.append(f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
        row.setdefault("end_reason", "error")
    if errors:
        row["error"] = " | ".join(e.strip().splitlines()[0] for e in errors)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{stem}.error.txt").write_text("\n\n".join(errors))
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    release_memory()
    row["rss_mb"] = round(_rss_mb(), 1)  # of the process that ran it: a leak shows as a steady climb
    return {k: _csv_value(v) for k, v in row.items()}


def _csv_value(v):
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return "inf" if math.isinf(v) and v > 0 else ("-inf" if math.isinf(v) else ("nan" if math.isnan(v) else round(v, 6)))
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _rss_mb() -> float:
    """Resident memory of this process (Linux /proc), MB; nan elsewhere."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return float("nan")


def release_memory() -> bool:
    """Hand what the last episode freed back to the OS: ``malloc_trim(0)`` returns the free
    pages inside glibc's heaps (glibc only returns the top of its heap by itself). No
    ``gc.collect()``: an episode leaves no reference cycles (a full collection after each found
    nothing to free and took 0.2-0.9 s). Returns whether the trim ran."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


def evaluate(spec: EvalSpec, *, progress: bool = True,
             on_row: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the episodes of ``spec`` that ``out_dir/episodes.csv`` does not hold yet, then write
    the report. Returns ``{"out_dir", "rows" (this call's), "results" (aggregate over every row
    in episodes.csv), "report", "rss_mb": (start, end)}``."""
    from tqdm import tqdm

    from . import report
    from .metrics import METRIC_KEYS, TOWN_KEYS

    spec = with_default_model(spec, log=lambda msg: print(msg, file=sys.stderr))
    spec.check()
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    town_keys = TOWN_KEYS if any(is_town(s) for s in spec.scenarios) else ()
    table = EpisodeCsv(out / "episodes.csv",
                       columns=CSV_COLUMNS_LEAD + tuple(METRIC_KEYS) + town_keys + CSV_COLUMNS_TAIL)
    missing = [k for k in town_keys if k not in table.columns]
    if missing:  # an episodes.csv begun without the town's columns would drop them from every row
        raise EvalConfigError(f"out_dir={str(out)!r}: {table.path.name} has no town column(s) {missing}; "
                              f"use another out_dir for the town suite")
    wanted = _episodes(spec)
    todo = [e for e in wanted if e not in table.done]
    if len(todo) < len(wanted):
        print(f"evaluate: skipping {len(wanted) - len(todo)} of {len(wanted)} episodes already in {table.path}",
              file=sys.stderr)
    rss0 = _rss_mb()  # before the first episode's imports, world and checkpoint
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=len(todo), desc="closed loop", unit="ep", disable=not progress or not todo)

    def done(row: dict[str, Any]) -> None:
        table.append(row)
        rows.append(row)
        if on_row is not None:
            on_row(row)
        bar.set_postfix_str(f"{row['scenario']} {row['driver']} seed {row['seed']}: {row.get('end_reason')}")
        bar.update(1)

    if spec.workers == 1 or len(todo) <= 1:
        for ep in todo:
            done(run_one(*ep, spec))
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(spec.workers, mp_context=mp.get_context("spawn"), initializer=limit_threads,
                                 initargs=(threads_per_worker(spec.workers),)) as pool:
            futures = [pool.submit(run_one, *ep, spec) for ep in todo]
            for fut in as_completed(futures):
                done(fut.result())
    bar.close()
    rss1 = _rss_mb()
    written = report.write_report(out)
    results = report.aggregate(report.read_episodes(out))
    n_err = sum(1 for r in rows if r.get("error"))
    print(f"evaluate: {len(rows)} episodes run ({n_err} with errors), {_rss_line(rss0, rss1, rows, spec.workers)}; "
          f"report in {out / 'results.md'}", file=sys.stderr)
    return {"out_dir": str(out), "rows": rows, "results": results, "report": written, "rss_mb": (rss0, rss1)}


def _rss_line(rss0: float, rss1: float, rows: list[dict[str, Any]], workers: int) -> str:
    """A steady footprint shows as the end close to after the first episode (the start is
    before the imports; the first episode includes the one-off loads)."""
    first, last = (rows[0].get("rss_mb"), rows[-1].get("rss_mb")) if rows else ("-", "-")
    if workers == 1 or len(rows) <= 1:
        return f"RSS {rss0:.0f} MB at the start, {first} after the first episode, {rss1:.0f} at the end"
    return f"RSS of this process {rss0:.0f} -> {rss1:.0f} MB, of the workers {first} after the first episode, {last} after the last"


def scenario_list(name_or_names: str | Sequence[str]) -> tuple[str, ...]:
    """'all', 'town' (every route of conf/town/routes.yaml), one name, or a list of names ->
    the scenario names."""
    from sim_pybullet.scenarios import SCENARIOS

    if isinstance(name_or_names, str):
        name_or_names = [name_or_names]
    names = list(name_or_names)
    if names == ["all"]:
        return tuple(SCENARIOS)
    if names == ["town"]:
        from sim_pybullet.scenarios import town

        return town.names()
    return tuple(names)


def town_routes(routes: Sequence[str] | None) -> tuple[str, ...]:
    """The town scenarios of ``routes`` (route names of conf/town/routes.yaml, ``r00`` ...,
    in the file's order); None: all of them. An unknown route fails naming it and the file."""
    from sim_pybullet.scenarios import town

    every = town.names()
    if routes is None:
        return every
    wanted = [town.PREFIX + str(r) for r in routes]
    bad = [r for r, w in zip(routes, wanted) if w not in every]
    if bad or not wanted or len(set(wanted)) != len(wanted):
        first, last = every[0][len(town.PREFIX):], every[-1][len(town.PREFIX):]
        what = f"route {bad[0]!r} is not a route of {town.ROUTES_FILE}; choose" if bad else \
            f"choose routes of {town.ROUTES_FILE}"
        raise EvalConfigError(f"routes={list(routes)!r}: {what} from {first} ... {last}, each once")
    return tuple(w for w in every if w in wanted)


__all__ = ["DRIVERS", "EvalConfigError", "EvalSpec", "LEARNED_DRIVERS", "REFERENCE_DRIVERS", "evaluate", "make_driver",
           "is_town", "release_memory", "run_one", "scenario_list", "town_routes"]
