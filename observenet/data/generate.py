"""Dataset generation: the privileged expert drives the scenarios while the lidar and the
perception stage record one occupancy grid and state per 10 Hz tick.

    python -m observenet.data.generate n_samples=90000 workers=2 out_dir=DIR
    python -m observenet.data.generate -m hydra/launcher=local shard_index=0,1 num_shards=2 workers=1 out_dir=DIR
    python -m observenet.data.generate -m hydra/launcher=slurm shard_index='range(0,30)' num_shards=30 out_dir=DIR

The dataset is cut into shards of ``samples_per_shard`` samples; shard ``k`` is a pure
function of the config and ``k`` (its episodes' scenarios and seeds derive from ``seed`` and
``k``), so shards can be generated in any order, by any process, on any machine, and the same
config always gives byte-identical shards. A job handles the shards ``k`` with
``k % num_shards == shard_index``; locally a process pool of ``workers`` runs them. Each shard
is written under a temporary name and renamed when complete: a re-run skips complete shards
and redoes partial ones, so a job killed at any moment (SIGKILL included; its pool workers die
with it) is resumed by running it again. The dataset's meta.json is written by whichever job
finds every shard in place after placing its own (the last to finish); re-running the command
as a single job is the finalise step when a job was lost (conf/generate.yaml).

The lidar casts only the rays that can give a point the perception filters keep
(``perception_ray_region``, ``GenerationSpec.lidar_culling``): about half of them, for the same
grids.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from sim_pybullet.config import exit_on_config_error

from ..config import GenerateConfig, check_grid, check_keys  # importing registers the schemas
from ..errors import is_int, is_number, need
from .expert import ExpertDriver
from ..perception import GridSpec, Perception, PerceptionConfig, sensor_to_ego
from ..provenance import RunInfo
from .format import (ARRAYS, FORMAT_VERSION, DatasetError, EpisodeRecord, pack_grids, read_shard, shard_name,
                     write_shard)


@dataclass(frozen=True)
class GenerationSpec:
    """Everything that determines the dataset's bytes (its hash names the cache directory)."""

    scenarios: tuple[str, ...]
    n_samples: int
    samples_per_shard: int
    seed: int
    grid: GridSpec = GridSpec()
    perception: PerceptionConfig = PerceptionConfig()
    lidar_noise_std_m: float = 0.02
    # Cast only the lidar rays that can yield a point the perception filters keep (see
    # ``perception_ray_region``): the same grids at half the rays; the noise draws differ.
    lidar_culling: bool = True
    # Who drives the recorded episodes: the privileged expert, or a closed-loop driver of
    # ``observenet.registry`` (on-policy data: the windows the planner itself meets), with the
    # trained model ``ckpt`` (a shipped name or a path) when it needs one.
    driver: str = "expert"
    ckpt: str | None = None

    def __post_init__(self) -> None:
        from sim_pybullet.scenarios import SCENARIOS

        from .. import registry

        bad = [s for s in self.scenarios if s not in SCENARIOS]
        need(not bad and len(self.scenarios) > 0, "scenarios", list(self.scenarios),
             f"unknown {bad}; valid: {', '.join(SCENARIOS)}")
        need(is_int(self.n_samples) and self.n_samples >= 1, "n_samples", self.n_samples, "must be >= 1")
        need(is_int(self.samples_per_shard) and self.samples_per_shard >= 1, "samples_per_shard",
             self.samples_per_shard, "must be >= 1")
        need(is_int(self.seed) and self.seed >= 0, "seed", self.seed, "must be >= 0")
        need(is_number(self.lidar_noise_std_m) and self.lidar_noise_std_m >= 0, "lidar_noise_std_m",
             self.lidar_noise_std_m, "must be >= 0 m")
        need(self.driver == "expert" or self.driver in registry.names(), "driver", self.driver,
             f"expert or a closed-loop driver: {', '.join(registry.names())}")
        entry = None if self.driver == "expert" else registry.get(self.driver)
        need(entry is None or not (entry.needs_model or entry.own_model) or self.ckpt, "ckpt", self.ckpt,
             f"driver {self.driver} needs a trained model (a shipped name or a checkpoint)")

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n_samples / self.samples_per_shard)

    def shard_samples(self, index: int) -> int:
        return min(self.samples_per_shard, self.n_samples - index * self.samples_per_shard)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["scenarios"] = list(self.scenarios)
        if self.driver == "expert":  # the expert's datasets keep the digests they had before ``driver``
            del d["driver"], d["ckpt"]
        return d

    def digest(self) -> str:
        import hashlib

        from sim_pybullet.scenarios import fingerprint

        # The scenarios' code is part of what a dataset is: a changed scenario must not reuse
        # a cache made by the old one.
        scen = {s: fingerprint(s) for s in self.scenarios}
        extra = {"scenario_code": scen}
        if self.ckpt is not None:  # the model's weights, not only its name, make the driving
            from .. import weights
            path = weights.paths(self.ckpt)[0] if weights.looks_like_name(self.ckpt) else Path(self.ckpt)
            extra["ckpt_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        blob = json.dumps({"format_version": FORMAT_VERSION, **self.to_dict(), **extra}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]

    def episode(self, shard: int, j: int) -> tuple[str, int]:
        """Scenario and scenario seed of episode ``j`` of shard ``shard``: the mix is cycled
        so every shard holds every scenario in turn."""
        name = self.scenarios[(shard * 7 + j) % len(self.scenarios)]
        return name, self.seed * 1_000_000 + shard * 1_000 + j


# Angular safety margin of the ray culling. The perception filters act in the body frame, in
# which the rays are fixed, so body pitch and roll change nothing; measured anyway over the
# six scenarios (two seeds each, expert driving): |pitch| <= 0.45 deg, |roll| <= 0.48 deg.
RAY_CULL_MARGIN_DEG = 1.0


def perception_ray_region(config: PerceptionConfig, margin_deg: float = RAY_CULL_MARGIN_DEG):
    """The ``sim_pybullet.lidar.RayRegion`` of the points that ``filter_points`` keeps (eqs.
    3-5, in the ego frame, which is the vehicle base frame the lidar's rays are defined in):
    ``LidarConfig(region=perception_ray_region(cfg))`` casts only the rays that can give such
    a point, and ``Perception`` builds the same grids from its scans as from full scans. For
    the closed loop as for generation."""
    from sim_pybullet.lidar import RayRegion

    return RayRegion(min_z_m=config.min_height_m, max_z_m=config.max_height_m,
                     max_distance_m=config.max_distance_m, fov_half_deg=config.fov_half_deg,
                     margin_deg=margin_deg)


def lidar_config(spec: GenerationSpec):
    """The lidar of the generation: default geometry, the spec's noise and ray culling."""
    from sim_pybullet.lidar import LidarConfig

    return LidarConfig(range_noise_std_m=spec.lidar_noise_std_m,
                       region=perception_ray_region(spec.perception) if spec.lidar_culling else None)


def closed_loop_driver(name: str, ckpt: str | None):
    """The registry's driver ``name``, on the model ``ckpt`` when given."""
    from ..eval.closed_loop import make_driver

    from .. import registry

    own = registry.get(name).own_model
    if own is not None:  # another system's model (LBC's student for DAgger): ckpt is its checkpoint
        return make_driver(name, None, **{own: ckpt})
    module = None
    if ckpt is not None:
        from ..model import ObserveNetModule
        module = ObserveNetModule.load(ckpt)
    return make_driver(name, module)


class Recorder:
    """Wraps a driver: perceives every tick's lidar scan into the grid layers and records them
    with the state, through the same ``Perception`` the closed-loop drivers use."""

    needs_lidar = True

    def __init__(self, driver, perception: Perception):
        self.driver = driver
        self.name = driver.name
        self.perception = perception
        self.grids: list[np.ndarray] = []
        self.moving: list[np.ndarray] = []
        self._moving_ids: set[int] = set()
        self.perceive_s = 0.0
        self.act_s = 0.0

    def reset(self, scenario) -> None:
        self._moving_ids = {a.vehicle.body_id for a in scenario.traffic}
        self.driver.reset(scenario)

    def act(self, obs):
        t0 = time.perf_counter()
        scan = obs.scan
        occ, mov = self.perception.occupancy_layers(sensor_to_ego(scan.points, scan.mount_xyz),
                                                    scan.point_body_ids, self._moving_ids)
        self.grids.append(occ)
        self.moving.append(mov)
        t1 = time.perf_counter()
        command = self.driver.act(obs)
        self.perceive_s += t1 - t0
        self.act_s += time.perf_counter() - t1
        return command


# (get, set) thread-count functions of the OpenBLAS builds numpy and scipy ship
_OPENBLAS_FUNCS = [(f"{pre}openblas_get_num_threads{suf}", f"{pre}openblas_set_num_threads{suf}")
                   for pre in ("scipy_", "") for suf in ("64_", "")]


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with every loaded OpenBLAS at one thread, then restore the counts.

    A generation process is single-threaded by design (parallelism is across processes), and
    OpenBLAS's thread hand-off on tiny problems is slow: the 2 x 2 Riccati solves behind every
    LQR path follower (25 per follower, one follower per vehicle and episode) measured 16 ms
    each with the default threads on a loaded 2-core machine and 0.7 ms with one, about 15%
    of the generation time. The results do not depend on it (2 x 2 problems run on one thread
    either way). Linux (reads /proc/self/maps); elsewhere a no-op.
    """
    restore = []
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower()
                            and line.split()[-1].startswith("/")})
    except OSError:
        paths = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)  # already loaded: the same handle
        except OSError:
            continue
        for get_name, set_name in _OPENBLAS_FUNCS:
            get, set_ = getattr(lib, get_name, None), getattr(lib, set_name, None)
            if get is not None and set_ is not None:
                restore.append((set_, int(get())))
                set_(1)
                break
    try:
        yield
    finally:
        for set_, n in restore:
            set_(n)


def generate_shard(root: Path, spec: GenerationSpec, index: int, progress=None) -> dict[str, Any]:
    """Generate shard ``index`` of ``spec`` into ``root``; returns timing shares."""
    from sim_pybullet import scenarios  # noqa: F401 - loads scipy (control) before the BLAS limit

    with single_threaded_blas():
        return _generate_shard(root, spec, index, progress)


def _generate_shard(root: Path, spec: GenerationSpec, index: int, progress=None) -> dict[str, Any]:
    from sim_pybullet import scenarios
    from sim_pybullet.runner import run_episode

    target = spec.shard_samples(index)
    perception = Perception(spec.grid, spec.perception)
    lidar_cfg = lidar_config(spec)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ARRAYS}
    body = None
    episodes: list[EpisodeRecord] = []
    n = route_n = 0
    timing = {"episode_s": 0.0, "perception_s": 0.0, "expert_s": 0.0, "raycast_s": 0.0, "physics_s": 0.0}
    driver = None if spec.driver == "expert" else closed_loop_driver(spec.driver, spec.ckpt)
    j = 0
    while n < target:
        name, seed = spec.episode(index, j)
        t0 = time.perf_counter()
        with scenarios.build(name, seed) as sc:
            rec = Recorder(driver or ExpertDriver(np.random.default_rng([spec.seed, index, j, 1])), perception)
            # The shard's last episode stops when the shard is full: no ticks simulated in vain.
            log = run_episode(sc, rec, lidar_config=lidar_cfg, lidar_rng=np.random.default_rng([spec.seed, index, j, 2]),
                              max_ticks=target - n)
        timing["episode_s"] += time.perf_counter() - t0
        timing["perception_s"] += rec.perceive_s
        timing["expert_s"] += rec.act_s
        timing["raycast_s"] += log.stage_s["lidar"]
        timing["physics_s"] += log.stage_s["physics"]
        if log.error:
            raise RuntimeError(f"episode {name} seed {seed} (shard {index}) failed: {log.error}")
        arr = log.arrays()
        length = len(rec.grids)  # max_ticks kept it within the shard
        if length > 0:
            cols["grids"].append(pack_grids(np.stack(rec.grids[:length])))
            cols["moving"].append(pack_grids(np.stack(rec.moving[:length])))
            cols["states"].append(arr["ego"][:length, :4].astype(np.float32))
            cols["commands"].append(arr["command"][:length].astype(np.float32))
            cols["t_s"].append(arr["t_s"][:length].astype(np.float32))
            cols["episode"].append(np.full(length, len(episodes), np.int32))
            cols["agents"].append(arr["agents"][:length][..., [0, 1, 3, 2]].astype(np.float32))  # [x, y, v, phi]
            route = sc.route.points.astype(np.float32)
            cols["routes"].append(route)
            body = _same_body(body, sc)
            episodes.append(EpisodeRecord(name, seed, n, length, route_n, len(route), log.end_reason,
                                          log.collisions + log.static_collisions, log.end_reason == "truncated",
                                          {k: float(v) for k, v in sc.info.items()},
                                          [r.polygon().round(3).tolist() for r in sc.world.layout.roads]))
            n += length
            route_n += len(route)
            if progress is not None:
                progress.put(length)
        j += 1
    m = max(a.shape[1] for a in cols["agents"])  # episodes with fewer vehicles are NaN-padded
    cols["agents"] = [np.pad(a, ((0, 0), (0, m - a.shape[1]), (0, 0)), constant_values=np.nan) for a in cols["agents"]]
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    write_shard(root, index, arrays, episodes, {"grid_shape": [spec.grid.cells, spec.grid.cells],
                                                "spec_digest": spec.digest(), "agent_body": body})
    return timing


def _same_body(body: dict | None, scenario) -> dict:
    """The body rectangle every vehicle of ``scenario`` has (``VehicleParams``: one per
    scenario); a shard holds one, so a scenario with another fails here."""
    p = scenario.ego.params
    this = {"length_m": p.length_m, "width_m": p.width_m, "centre_offset_m": p.centre_offset_m}
    if any(a.vehicle.params != p for a in scenario.traffic) or (body is not None and body != this):
        raise ValueError(f"scenario {scenario.name}: the shard's vehicles must share one body, got {this} and {body}")
    return this


def _shard_complete(root: Path, index: int, spec: GenerationSpec) -> bool:
    path = root / shard_name(index)
    if not path.exists():
        return False
    try:
        shard = read_shard(path, verify=True, grid_shape=(spec.grid.cells, spec.grid.cells), privileged=True)
    except DatasetError as exc:
        print(f"generate: rebuilding {path}: {exc}", file=sys.stderr)
        return False
    return shard.meta.get("spec_digest") == spec.digest() and shard.meta["n_samples"] == spec.shard_samples(index)


def _write_text_atomic(path: Path, text: str) -> None:
    """Write ``path`` through a temporary file of this process and a rename: a reader (or a
    job killed midway) never sees a partial file, and concurrent jobs writing the same file
    (they write the same bytes) do not clobber each other's temporary."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def dataset_complete(root: Path, spec: GenerationSpec) -> bool:
    """Every shard of ``spec`` is in ``root`` (a shard directory exists only once complete),
    generated from this spec."""
    for k in range(spec.n_shards):
        path = root / shard_name(k) / "meta.json"
        try:
            meta = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        if meta.get("spec_digest") != spec.digest() or meta.get("n_samples") != spec.shard_samples(k):
            return False
    return True


def write_dataset_meta(root: Path, spec: GenerationSpec) -> None:
    """The dataset's meta.json, once every shard is there (it lists their counts). It holds
    nothing but the spec and the shards' metadata, so whichever job writes it, and however
    often, it is the same bytes."""
    shards = []
    for k in range(spec.n_shards):
        meta = json.loads((root / shard_name(k) / "meta.json").read_text())
        shards.append({"name": shard_name(k), "n_samples": meta["n_samples"], "n_episodes": meta["n_episodes"],
                       "checksums": meta["checksums"]})
    meta = {"format_version": FORMAT_VERSION, "spec": spec.to_dict(), "spec_digest": spec.digest(),
            "n_samples": sum(s["n_samples"] for s in shards),
            "n_episodes": sum(s["n_episodes"] for s in shards), "shards": shards}
    _write_text_atomic(root / "meta.json", json.dumps(meta, indent=1, sort_keys=True))


_progress_queue = None  # a pool worker's progress queue, set by _init_worker


def _init_worker(queue, parent_pid: int) -> None:
    """Pool worker start-up: the progress queue (passed at process creation, as
    multiprocessing queues must be) and, on Linux, death with the parent. A job killed with
    SIGKILL (or by the OOM killer) takes its pool along instead of leaving orphans that
    would go on writing shards a re-run writes too."""
    global _progress_queue
    _progress_queue = queue
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)


def _worker(root: str, spec: GenerationSpec, index: int) -> tuple[int, dict[str, Any]]:
    return index, generate_shard(Path(root), spec, index, _progress_queue)


def generate(spec: GenerationSpec, out_dir: str | Path, *, workers: int = 1, shard_index: int = 0,
             num_shards: int = 1, progress: bool = True) -> dict[str, Any]:
    """Generate (or complete) the shards of ``spec`` this job owns; returns a summary."""
    from tqdm import tqdm

    if not (is_int(workers) and workers >= 1):
        raise ValueError(f"workers={workers!r}: must be an integer >= 1")
    if not (is_int(num_shards) and num_shards >= 1):
        raise ValueError(f"num_shards={num_shards!r}: must be an integer >= 1")
    if not (is_int(shard_index) and 0 <= shard_index < num_shards):
        raise ValueError(f"shard_index={shard_index!r}: must be an integer in [0, num_shards={num_shards})")
    root = Path(out_dir).expanduser()
    root.mkdir(parents=True, exist_ok=True)
    _write_text_atomic(root / "spec.json", json.dumps({"spec_digest": spec.digest(), **spec.to_dict()}, indent=1))
    mine = [k for k in range(spec.n_shards) if k % num_shards == shard_index]
    todo = [k for k in mine if not _shard_complete(root, k, spec)]
    skipped = len(mine) - len(todo)
    if skipped:
        print(f"generate: {skipped} of {len(mine)} shards already complete in {root}", file=sys.stderr)
    total = sum(spec.shard_samples(k) for k in todo)
    timings: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    bar = tqdm(total=total, unit="sample", desc="generate", disable=not progress, smoothing=0.1)
    if workers == 1 or len(todo) <= 1:
        class _Bar:
            def put(self, k):
                bar.update(k)
        for k in todo:
            timings.append(generate_shard(root, spec, k, _Bar()))
    else:
        ctx = multiprocessing.get_context()
        queue = ctx.Queue()
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                 initializer=_init_worker, initargs=(queue, os.getpid())) as pool:
            futures = [pool.submit(_worker, str(root), spec, k) for k in todo]
            pending = set(futures)
            while pending:
                while not queue.empty():
                    bar.update(queue.get())
                done = {f for f in pending if f.done()}
                for f in done:
                    timings.append(f.result()[1])  # re-raises a worker's exception
                pending -= done
                time.sleep(0.2)
            while not queue.empty():
                bar.update(queue.get())
    bar.close()
    wall = time.perf_counter() - t0
    # Fan-out: every job checks after renaming its own shards into place, so the job that
    # finishes last sees them all and writes meta.json (two at once write the same bytes).
    complete = dataset_complete(root, spec)
    if complete:
        write_dataset_meta(root, spec)
    return {"out_dir": str(root), "shards_generated": len(todo), "shards_skipped": skipped,
            "samples_generated": total, "wall_s": wall, "complete": complete, "timings": timings}


# -- command line (Hydra stays here) ---------------------------------------------------------

def spec_from_config(cfg) -> GenerationSpec:
    """A GenerationSpec from the composed config; a bad value raises ValueError naming it."""
    c = OmegaConf.to_container(cfg, resolve=True)
    check_keys(c, GenerateConfig)  # a +key=value nothing reads
    grid = check_grid(c["grid"], "grid")
    try:
        perception = PerceptionConfig(**c["perception"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"perception: {exc}") from exc
    return GenerationSpec(tuple(c["scenarios"]), c["n_samples"], c["samples_per_shard"], c["seed"],
                          grid, perception, c["lidar_noise_std_m"], bool(c.get("lidar_culling", True)),
                          str(c.get("driver", "expert")), c.get("ckpt"))


def cache_root() -> Path:
    """``$OBSERVENET_CACHE``, else ``~/.cache/observenet``: outside the work tree, so that a kept
    machine keeps its datasets when the checkout is laid anew."""
    env = os.environ.get("OBSERVENET_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "observenet"


def default_out_dir(spec: GenerationSpec) -> Path:
    """The dataset cache: ``<cache_root()>/datasets/<digest of the spec>``."""
    return cache_root() / "datasets" / spec.digest()


def _main(cfg) -> dict[str, Any]:
    spec = spec_from_config(cfg)
    out = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(spec)
    summary = generate(spec, out, workers=cfg.workers, shard_index=cfg.shard_index, num_shards=cfg.num_shards)
    # the command and commit of each job that ends: `python -m observenet.weights export` copies
    # them into the card of a model trained on these data
    RunInfo(out).start(shard_index=cfg.shard_index, num_shards=cfg.num_shards)
    summary.pop("timings")
    print(json.dumps(summary), file=sys.stderr)
    return summary


# conf/ sits at the repository root (see sim_pybullet.config.CONF_DIR): editable install.
@hydra.main(version_base="1.3", config_path="../../conf", config_name="generate")
def main(cfg: DictConfig) -> None:
    with exit_on_config_error("generate", ValueError, DatasetError):
        _main(cfg)


if __name__ == "__main__":
    main()
