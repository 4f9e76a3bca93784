"""Dataset generation, on-disk format, windows and the DataModule, on small datasets."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from observenet.data.datamodule import ObserveNetDataModule
from observenet.data.dataset import (frame_stride, horizon_frames, list_episodes, open_splits,
                                     split_episodes)
from observenet.data.format import DatasetError, read_shard, shard_name
from observenet.data.generate import GenerationSpec, generate
from observenet.perception import GridSpec

SPEC = GenerationSpec(("overtake", "side_cutoff_left", "rear_passby"), n_samples=100, samples_per_shard=50, seed=3)


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in ("spec.json", "run_info.json")}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ds")
    summary = generate(SPEC, root, workers=1, progress=False)
    assert summary["complete"] and summary["shards_generated"] == 2
    return root


def test_dataset_meta_and_counts(dataset):
    meta = json.loads((dataset / "meta.json").read_text())
    assert meta["n_samples"] == 100 and len(meta["shards"]) == 2
    shard = read_shard(dataset / shard_name(0), verify=True, grid_shape=(128, 128))
    a = shard.arrays
    assert isinstance(a["grids"], np.memmap), "shards are memory-mapped, not loaded"
    assert a["grids"].shape == (50, 128, 16) and a["grids"].dtype == np.uint8
    assert a["states"].shape == (50, 4) and a["states"].dtype == np.float32
    lengths = [e.length for e in shard.episodes]
    assert sum(lengths) == 50
    assert [e.start for e in shard.episodes] == list(np.cumsum([0] + lengths[:-1]))
    assert np.array_equal(np.unique(a["episode"]), np.arange(len(lengths)))
    # a grid is mostly free with some occupied cells; the moving layer is a subset of them
    grids = np.unpackbits(np.asarray(a["grids"]), axis=-1)
    moving = np.unpackbits(np.asarray(a["moving"]), axis=-1)
    assert 0.001 < grids.mean() < 0.3
    assert np.all(moving <= grids)
    assert moving.sum() > 0, "the other car's hits are labelled as moving"


@pytest.mark.slow
def test_generation_is_deterministic_and_resumable(dataset, tmp_path):
    again = tmp_path / "again"
    generate(SPEC, again, workers=2, progress=False)  # a process pool gives the same bytes
    assert _digests(again) == _digests(dataset)
    # complete shards are skipped, a broken or partial one is rebuilt, the others untouched
    keep = (again / shard_name(0) / "grids.npy").stat().st_mtime_ns
    (again / shard_name(1) / "states.npy").write_bytes(b"garbage")
    (again / (shard_name(1) + ".partial")).mkdir()
    summary = generate(SPEC, again, workers=1, progress=False)
    assert summary["shards_skipped"] == 1 and summary["shards_generated"] == 1
    assert (again / shard_name(0) / "grids.npy").stat().st_mtime_ns == keep
    assert _digests(again) == _digests(dataset)


def test_shard_split_across_jobs(dataset, tmp_path):
    out = tmp_path / "jobs"
    shutil.copytree(dataset / shard_name(0), out / shard_name(0))  # job 0 is done
    s1 = generate(SPEC, out, shard_index=1, num_shards=2, progress=False)
    assert s1["shards_generated"] == 1 and s1["shards_skipped"] == 0  # shard 0 is not its share
    assert s1["complete"] and (out / "meta.json").exists()
    assert _digests(out) == _digests(dataset)


@pytest.mark.parametrize("damage, match", [
    (lambda d: (d / "grids.npy").write_bytes((d / "grids.npy").read_bytes()[:-100]), "truncated|rows"),
    (lambda d: (d / "commands.npy").unlink(), "commands.npy is missing"),
    (lambda d: (d / "meta.json").write_text(json.dumps({**json.loads((d / "meta.json").read_text()), "format_version": 99})), "format version 99"),
])
def test_broken_shards_name_the_file_and_the_fix(dataset, tmp_path, damage, match):
    bad = tmp_path / "bad"
    shutil.copytree(dataset / shard_name(0), bad)
    damage(bad)
    with pytest.raises(DatasetError, match=match) as err:
        read_shard(bad)
    assert str(bad) in str(err.value)
    assert "generate" in str(err.value)


def test_checksum_mismatch_is_caught(dataset, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(dataset / shard_name(0), bad)
    states = np.load(bad / "states.npy")
    states[0, 0] += 1.0
    np.save(bad / "states.npy", states)
    read_shard(bad)  # same size: only the checksum tells
    with pytest.raises(DatasetError, match="checksum"):
        read_shard(bad, verify=True)


def test_missing_dataset_and_wrong_grid(dataset, tmp_path):
    with pytest.raises(DatasetError, match="does not exist.*observenet.data.generate"):
        list_episodes(tmp_path / "nope")
    with pytest.raises(DatasetError, match=r"\(128, 128\).*\(64, 64\)"):
        open_splits(dataset, grid=GridSpec(size_m=51.2, resolution_m=0.8), tau_i=3, horizon_s=1.0, frame_dt_s=0.5)


def test_windows_stay_inside_episodes_in_the_anchor_frame(dataset):
    splits = open_splits(dataset, grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5)
    ds = splits["train"]
    assert len(ds) > 0
    item = ds[len(ds) // 2]
    assert item["past_grids"].shape == (3, 128, 128)
    assert item["future_grids"].shape == (2, 128, 128)
    assert item["route"].shape == (128, 128) and item["route"].sum() > 10
    past, fut = item["past_states"].numpy(), item["future_states"].numpy()
    np.testing.assert_allclose(past[-1, [0, 1, 3]], 0.0, atol=1e-5)  # the anchor is the origin
    # the expert drives forward: later frames lie ahead in the anchor frame
    assert past[0, 0] < 0 < fut[0, 0] < fut[1, 0]
    # every window's rows lie inside one episode
    stride, k = frame_stride(0.5), horizon_frames(1.0, 0.5)
    for shard_i, t, ep in ds.index:
        e = read_shard(ds.shard_paths[shard_i]).episodes[ep]
        assert e.start <= t - 2 * stride and t + k * stride < e.start + e.length


@pytest.mark.slow
def test_precomputed_windows_equal_the_computed_ones_and_resume(dataset, monkeypatch, tmp_path):
    from observenet.data.windows import WindowSpec, build_windows, window_cache_dir

    monkeypatch.setenv("OBSERVENET_CACHE", str(tmp_path))
    spec = WindowSpec(tau_i=3, horizon_s=1.0, frame_dt_s=0.5)
    cache = build_windows(dataset, spec, SPEC.grid, workers=1, progress=False)
    assert cache == window_cache_dir(dataset, spec, SPEC.grid) and cache.is_relative_to(tmp_path)
    kw = dict(grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5, motion_prior=True, with_moving=True)
    computed, cached = open_splits(dataset, **kw), open_splits(dataset, **kw, windows=cache)
    n = 0
    for split in ("train", "val", "test"):
        assert len(cached[split]) == len(computed[split])
        for i in range(len(computed[split])):
            a, b = computed[split][i], cached[split][i]
            assert a.keys() == b.keys() == {"past_grids", "future_grids", "route", "past_states",
                                            "future_states", "motion_prior", "future_moving"}
            for key in a:
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (split, i, key)
            n += 1
    assert len(computed["train"]) > 0 and n == sum(json.loads((cache / "meta.json").read_text())["windows"].values())
    # without the optional layers the cache serves the same subset of keys
    plain = open_splits(dataset, grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5, windows=cache)["train"][0]
    assert set(plain) == {"past_grids", "future_grids", "route", "past_states", "future_states"}
    # an interrupted build resumes: only the missing shard is computed again
    frames = sorted(cache.glob("*.frames.npy"))
    kept_mtime = frames[0].stat().st_mtime_ns
    (cache / "meta.json").unlink()
    frames[1].unlink()
    build_windows(dataset, spec, SPEC.grid, workers=1, progress=False)
    assert frames[1].exists() and frames[0].stat().st_mtime_ns == kept_mtime
    # a pool of worker processes writes the same bytes
    monkeypatch.setenv("OBSERVENET_CACHE", str(tmp_path / "pool"))
    pooled = build_windows(dataset, spec, SPEC.grid, workers=2, progress=False)
    assert pooled != cache and sorted(p.name for p in pooled.glob("*.npy")) == sorted(p.name for p in cache.glob("*.npy"))
    assert all((pooled / p.name).read_bytes() == p.read_bytes() for p in cache.glob("*.npy"))
    # another horizon is another cache; a truncated one fails naming the file and the fix
    assert window_cache_dir(dataset, WindowSpec(3, 1.5, 0.5), SPEC.grid) != cache
    import observenet.data.windows as windows_module
    with monkeypatch.context() as m:  # so is another computation of the windows
        m.setattr(windows_module, "_code_fingerprint", lambda: "changed")
        assert window_cache_dir(dataset, spec, SPEC.grid) != pooled
    np.save(frames[0], np.zeros((1, 1, 1, 1), np.uint8))
    with pytest.raises(DatasetError, match=f"{frames[0].name} holds 1 windows.*delete"):
        open_splits(dataset, **kw, windows=cache)["train"][0]


def test_split_is_by_episode():
    from observenet.data.dataset import EpisodeRef

    refs = [EpisodeRef(0, i, "overtake", i, 10 * i, 10) for i in range(20)]
    sp = split_episodes(refs, seed=0)
    assert [len(sp[k]) for k in ("train", "val", "test")] == [16, 2, 2]
    seen = [(e.shard, e.episode) for k in sp for e in sp[k]]
    assert len(seen) == len(set(seen)) == 20
    assert split_episodes(refs, seed=0) == sp


def test_datamodule_generates_when_missing(tmp_path):
    spec = GenerationSpec(("overtake",), n_samples=40, samples_per_shard=40, seed=1)
    dm = ObserveNetDataModule(spec=spec, data_dir=str(tmp_path / "dm"), tau_i=2, horizon_s=0.5,
                              frame_dt_s=0.5, batch_size=4, generate_workers=1)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["past_grids"].shape == (4, 2, 128, 128)
    assert batch["future_states"].shape == (4, 1, 4)


@pytest.mark.parametrize("kwargs, match", [
    ({"frame_dt_s": 0.25}, "frame_dt_s=0.25"),
    ({"horizon_s": -1.0}, "horizon_s=-1.0"),
    ({"batch_size": 0}, "batch_size=0"),
])
def test_datamodule_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ObserveNetDataModule(spec=SPEC, **kwargs)


@pytest.mark.parametrize("override, match", [
    pytest.param("n_samples=0", "n_samples=0", marks=pytest.mark.slow),
    ("scenarios=[nope]", "nope.*valid: overtake"),
    pytest.param("grid.resolution_m=0", r"grid\.resolution_m=0: must be > 0 m", marks=pytest.mark.slow),
    pytest.param("workers=0", "workers=0", marks=pytest.mark.slow),
    pytest.param("n_samples=abc", "n_samples", marks=pytest.mark.slow),
])
def test_generate_cli_bad_input(override, match, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "observenet.data.generate", override, f"out_dir={tmp_path}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    import re
    assert re.search(match, proc.stderr), proc.stderr


@pytest.mark.slow
def test_inspect_cli(dataset, tmp_path):
    out = tmp_path / "m.png"
    proc = subprocess.run([sys.executable, "-m", "observenet.data.inspect", str(dataset), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "overtake" in proc.stdout and "total" in proc.stdout
    assert out.stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("scenario, seed", [("multi_vehicle", 0), ("overtake", 1)])
def test_ray_culling_changes_no_grid(scenario, seed):
    """The culled lidar of the generation (noise 0) casts about half the rays, its kept rays
    report bit-identical hits, no skipped ray's hit passes the perception filters, and the
    occupancy and moving layers are identical to the full scan's, tick after tick."""
    from observenet.data.generate import perception_ray_region
    from observenet.data.expert import ExpertDriver
    from observenet.perception import Perception, PerceptionConfig, sensor_to_ego
    from sim_pybullet import scenarios
    from sim_pybullet.lidar import Lidar, LidarConfig
    from sim_pybullet.runner import run_episode

    perception = Perception(GridSpec(), PerceptionConfig())
    seen = {"ticks": 0, "moving": 0}

    class Compare:
        name, needs_lidar = "compare", False

        def __init__(self):
            self.expert = ExpertDriver(np.random.default_rng(seed))

        def reset(self, sc):
            self.expert.reset(sc)
            self.full = Lidar(sc.ego, LidarConfig())
            self.culled = Lidar(sc.ego, LidarConfig(region=perception_ray_region(perception.config)))
            assert self.culled.n_cast < 0.52 * self.full.n_cast
            self.moving = {a.vehicle.body_id for a in sc.traffic}

        def act(self, obs):
            a, b = self.full.scan(), self.culled.scan()
            cast = np.zeros(a.ranges_m.size, bool)
            cast[self.culled.cast_index] = True
            np.testing.assert_array_equal(b.ranges_m.reshape(-1)[cast], a.ranges_m.reshape(-1)[cast])
            np.testing.assert_array_equal(b.body_ids.reshape(-1)[cast], a.body_ids.reshape(-1)[cast])
            assert np.all(b.body_ids.reshape(-1)[~cast] == -1) and np.all(np.isinf(b.ranges_m.reshape(-1)[~cast]))
            hit = a.body_ids.reshape(-1) >= 0
            skipped_hits = self.full.directions[~cast & hit] * a.ranges_m.reshape(-1)[~cast & hit, None]
            assert not perception.filter(sensor_to_ego(skipped_hits, a.mount_xyz)).any()
            la = perception.occupancy_layers(sensor_to_ego(a.points, a.mount_xyz), a.point_body_ids, self.moving)
            lb = perception.occupancy_layers(sensor_to_ego(b.points, b.mount_xyz), b.point_body_ids, self.moving)
            np.testing.assert_array_equal(la[0], lb[0])
            np.testing.assert_array_equal(la[1], lb[1])
            seen["ticks"] += 1
            seen["moving"] += int(la[1].any())
            return self.expert.act(obs)

    with scenarios.build(scenario, seed) as sc:
        log = run_episode(sc, Compare(), max_ticks=60)
    assert log.error is None, log.error
    assert seen["ticks"] == 60
    assert seen["moving"] >= 10, "other vehicles were in view: the moving layer was compared too"


@pytest.mark.slow
def test_launcher_fan_out_equals_one_process(dataset, tmp_path):
    """Two shard jobs run by Hydra's joblib launcher (conf/hydra/launcher/local.yaml) give the
    single-process dataset byte for byte, meta.json included (the last job writes it)."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    out = tmp_path / "fan"
    cmd = [sys.executable, "-m", "observenet.data.generate", "-m", "hydra/launcher=local",
           "shard_index=0,1", "num_shards=2", "workers=1", f"out_dir={out}",
           f"hydra.sweep.dir={tmp_path / 'sweep'}", f"scenarios=[{','.join(SPEC.scenarios)}]",
           f"n_samples={SPEC.n_samples}", f"samples_per_shard={SPEC.samples_per_shard}", f"seed={SPEC.seed}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "sweep" / "0").is_dir() and (tmp_path / "sweep" / "1").is_dir()  # two jobs
    assert _digests(out) == _digests(dataset)
    # the provenance a card copies: the job's command, as typed (the jobs may overwrite each other's start)
    info = json.loads((out / "run_info.json").read_text())
    assert info["command"].startswith("python -m observenet.data.generate") and "num_shards=2" in info["command"]
    assert info["num_shards"] == 2 and info["commit"]


def test_a_changed_scenario_changes_the_dataset_digest(monkeypatch):
    """The cache key covers the scenarios' code: a new parameter range or a version bump must
    not reuse a dataset generated by the old scenario."""
    import sim_pybullet.scenarios as sc
    from observenet.perception import PerceptionConfig

    spec = GenerationSpec(("overtake", "opposite"), 100, 50, 0, GridSpec(), PerceptionConfig(), 0.02)
    base = spec.digest()
    assert GenerationSpec(("overtake", "opposite"), 100, 50, 0, GridSpec(), PerceptionConfig(), 0.02).digest() == base
    monkeypatch.setattr(sc, "SCENARIOS_VERSION", sc.SCENARIOS_VERSION + 1)
    assert spec.digest() != base
    monkeypatch.undo()
    original = sc.BUILDERS["overtake"]

    def wider(seed, *, ego_speed_mps=(7.0, 12.0), **kw):
        return original(seed, ego_speed_mps=ego_speed_mps, **kw)
    monkeypatch.setitem(sc.BUILDERS, "overtake", wider)
    assert spec.digest() != base
    # ... and only the scenarios in the spec count
    only_opposite = GenerationSpec(("opposite",), 100, 50, 0, GridSpec(), PerceptionConfig(), 0.02)
    before = only_opposite.digest()
    monkeypatch.undo()
    assert only_opposite.digest() == before


def test_on_policy_data_names_its_driver_and_model_in_the_digest(tmp_path):
    from dataclasses import replace

    expert = GenerationSpec(("overtake",), 100, 50, 0)
    assert "driver" not in expert.to_dict() and "ckpt" not in expert.to_dict()  # the expert's digests stay
    cv = replace(expert, driver="const_vel")
    assert cv.to_dict()["driver"] == "const_vel" and cv.digest() != expert.digest()
    h5s = replace(expert, driver="observenet", ckpt="h5s")
    copy = tmp_path / "h5s_copy.pt"
    from observenet import weights
    copy.write_bytes(weights.paths("h5s")[0].read_bytes())
    before = replace(h5s, ckpt=str(copy)).digest()
    assert before != h5s.digest()  # another name for the same weights: the name counts too
    copy.write_bytes(copy.read_bytes()[:-4] + b"\0\0\0\0")  # other weights at the same path
    assert replace(h5s, ckpt=str(copy)).digest() != before
    with pytest.raises(ValueError, match="driver='nope': expert or a closed-loop driver: dwa, observenet"):
        replace(expert, driver="nope")
    with pytest.raises(ValueError, match="ckpt=None: driver observenet needs a trained model"):
        replace(expert, driver="observenet")


@pytest.mark.slow
def test_a_closed_loop_driver_drives_the_recorded_episodes(tmp_path):
    spec = GenerationSpec(("overtake",), n_samples=40, samples_per_shard=40, seed=3, driver="const_vel")
    summary = generate(spec, tmp_path / "cv", workers=1, progress=False)
    assert summary["complete"]
    paths, refs = list_episodes(tmp_path / "cv")
    shard = read_shard(paths[0])
    assert sum(r.length for r in refs) == 40 and shard.arrays["grids"].shape[0] == 40
    expert = generate(GenerationSpec(("overtake",), n_samples=40, samples_per_shard=40, seed=3), tmp_path / "ex",
                      workers=1, progress=False)
    assert expert["complete"]
    # the same episode start, another driver: the ego's commands differ
    other = read_shard(list_episodes(tmp_path / "ex")[0][0])
    assert not np.array_equal(shard.arrays["commands"], other.arrays["commands"])


@pytest.mark.parametrize("prior_gap_s", [None, 0.2])
def test_the_closed_loops_motion_prior_equals_the_windows(dataset, prior_gap_s):
    """One featurisation path: a recorded episode's ticks pushed into an AugmentedMemory give the
    window's past grids and its motion prior, to the cell, with the flow over the two newest frames
    and over a 0.2 s gap (the lidar frame 2 ticks before the newest)."""
    from observenet.memory import AugmentedMemory, motion_prior, network_inputs

    ds = open_splits(dataset, grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5, motion_prior=True,
                     prior_gap_s=prior_gap_s)["train"]
    item_i = len(ds) // 2
    shard_i, t, ep = (int(v) for v in ds.index[item_i])
    shard = read_shard(ds.shard_paths[shard_i])
    e = shard.meta["episodes"][ep]
    grids, states = np.asarray(shard.arrays["grids"]), np.asarray(shard.arrays["states"], np.float64)
    from observenet.data.format import unpack_grids
    memory = AugmentedMemory(tau_i=3, frame_dt_s=0.5)
    first = t - ((t - e["start"]) // 5) * 5  # the episode's first tick on the anchor's 0.5 s phase: kept first
    for tick in range(first, t + 1):
        memory.push(0.1 * (tick - e["start"]), unpack_grids(grids[tick:tick + 1], 128)[0], states[tick])
    assert memory.ready and memory.frames()[2][-1] == pytest.approx(0.1 * (t - e["start"]))
    window = ds.compute(item_i)
    past, _, _ = network_inputs(memory, np.zeros((2, 2)), SPEC.grid)
    np.testing.assert_array_equal(past, window["past_grids"].numpy())
    prior = motion_prior(memory, past, 2, "farneback", prior_gap_s, SPEC.grid)
    np.testing.assert_array_equal(prior, window["motion_prior"].numpy())
    if prior_gap_s is not None:  # the gap changes the prior: it is not the two-frame one
        two_frame = open_splits(dataset, grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5,
                                motion_prior=True)["train"].compute(item_i)["motion_prior"].numpy()
        assert not np.array_equal(prior, two_frame)


@pytest.mark.parametrize("gap, match", [(0.5, "shorter than frame_dt_s"), (0.15, "multiple of the 0.1 s")])
def test_a_prior_gap_outside_the_frame_fails_naming_it(dataset, gap, match):
    with pytest.raises(ValueError, match=match):
        open_splits(dataset, grid=SPEC.grid, tau_i=3, horizon_s=1.0, frame_dt_s=0.5, motion_prior=True,
                    prior_gap_s=gap)
