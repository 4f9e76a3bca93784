"""Augmented Memory: one frame per frame_dt, ring eviction, validation, warping to one frame."""

from __future__ import annotations

import numpy as np
import pytest

from observenet.memory import AugmentedMemory
from observenet.perception import GridSpec, rasterise_points, world_to_ego

SPEC = GridSpec()


def grid_of(value: int) -> np.ndarray:
    return np.full(SPEC.shape, value % 2, np.uint8)


def test_keeps_one_frame_per_frame_dt_and_evicts_the_oldest():
    mem = AugmentedMemory(tau_i=3, frame_dt_s=0.3, tick_dt_s=0.1)
    kept = []
    for i in range(19):  # t = 0.0 .. 1.8, ten-ticks-per-second times as a world computes them
        t = i * 0.1
        g = np.zeros(SPEC.shape, np.uint8)
        g[i, 0] = 1
        if mem.push(t, g, [i, 2.0 * i, 1.0, 0.1]):
            kept.append(i)
        assert mem.ready == (len(kept) >= 3)
        assert len(mem) == min(len(kept), 3)
    assert kept == [0, 3, 6, 9, 12, 15, 18]
    grids, states, times = mem.frames()
    assert grids.shape == (3, *SPEC.shape) and grids.dtype == np.uint8
    assert states.shape == (3, 4) and states.dtype == np.float32 and times.shape == (3,)
    np.testing.assert_allclose(times, [1.2, 1.5, 1.8])
    np.testing.assert_array_equal(states[:, 0], [12, 15, 18])
    for k, i in enumerate([12, 15, 18]):
        assert grids[k, i, 0] == 1 and grids[k].sum() == 1
    # Next kept tick evicts the oldest.
    assert not mem.push(1.9, grid_of(0), [0, 0, 0, 0]) and not mem.push(2.0, grid_of(0), [0, 0, 0, 0])
    assert mem.push(2.1, grid_of(1), [21, 0, 0, 0])
    _, states, times = mem.frames()
    np.testing.assert_allclose(times, [1.5, 1.8, 2.1])
    np.testing.assert_array_equal(states[:, 0], [15, 18, 21])


def test_frames_are_copies_and_partial_before_ready():
    mem = AugmentedMemory(4, 0.1)
    with pytest.raises(RuntimeError):
        mem.frames()
    mem.push(0.0, grid_of(1), [1, 2, 3, 4])
    mem.push(0.1, grid_of(0), [5, 6, 7, 8])
    grids, states, _ = mem.frames()
    assert not mem.ready and grids.shape[0] == 2
    grids[:] = 7
    states[:] = 0
    grids2, states2, _ = mem.frames()
    assert grids2[0].max() == 1 and states2[1, 3] == 8


def test_frame_dt_equal_to_the_tick_keeps_every_tick_and_a_skipped_tick_does_not_shift():
    mem = AugmentedMemory(5, 0.1)
    assert all(mem.push(i * 0.1, grid_of(i), [i, 0, 0, 0]) for i in range(5))
    mem = AugmentedMemory(5, 0.2)
    pushed = [0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7, 0.8]  # the tick at 0.4 s is missing
    kept = [t for t in pushed if mem.push(t, grid_of(0), [0, 0, 0, 0])]
    assert kept == [0.0, 0.2, 0.5, 0.7]


@pytest.mark.parametrize("frame_dt", [0.25, 0.0, -0.3, 0.05, float("nan"), float("inf"), "0.3"])
def test_rejects_frame_dt_that_is_not_a_multiple_of_the_tick(frame_dt):
    with pytest.raises(ValueError, match=r"frame_dt_s.*tick"):
        AugmentedMemory(3, frame_dt, 0.1)


@pytest.mark.parametrize("kwargs", [dict(tau_i=0, frame_dt_s=0.1), dict(tau_i=2.5, frame_dt_s=0.1),
                                    dict(tau_i=3, frame_dt_s=0.1, tick_dt_s=0.0)])
def test_rejects_bad_sizes(kwargs):
    with pytest.raises(ValueError):
        AugmentedMemory(**kwargs)


def test_push_validation_and_reset():
    mem = AugmentedMemory(3, 0.1)
    mem.push(1.0, grid_of(0), [0, 0, 0, 0])
    with pytest.raises(ValueError, match="increase"):
        mem.push(1.0, grid_of(0), [0, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        mem.push(1.1, np.zeros((64, 64), np.uint8), [0, 0, 0, 0])
    with pytest.raises(ValueError, match="state"):
        mem.push(1.2, grid_of(0), [0, 0, 0])
    mem.reset()
    assert len(mem) == 0 and not mem.ready
    assert mem.push(0.0, np.zeros((64, 64), np.uint8), [0, 0, 0, 0])  # a new episode, a new size
    assert mem.frames()[0].shape == (1, 64, 64)


def test_accepts_ego_states():
    from sim_pybullet.state import EgoState

    mem = AugmentedMemory(2, 0.1)
    mem.push(0.0, grid_of(0), EgoState(1.0, 2.0, 3.0, 0.5, 9.0))
    np.testing.assert_allclose(mem.frames()[1][0], [1.0, 2.0, 3.0, 0.5])


def test_frames_in_warps_history_into_the_newest_frame():
    """A static world seen from an ego driving 1.6 m (two cells) per frame along +x: warped into
    the newest frame, every history grid equals the newest grid where all frames see."""
    obstacles = np.array([[130.4, 22.0], [118.0, 14.0], [145.2, 30.4], [124.4, 20.4]])
    mem = AugmentedMemory(4, 0.2)
    for i in range(8):
        x = 100.0 + 0.8 * i
        pose = (x, 20.0, 0.0)
        mem.push(0.1 * i, rasterise_points(world_to_ego(obstacles, pose), SPEC), [x, 20.0, 8.0, 0.0])
    assert mem.ready
    grids, states, _ = mem.frames()
    warped = mem.frames_in(spec=SPEC)
    assert warped.shape == grids.shape
    for k in range(4):
        np.testing.assert_array_equal(warped[k], grids[-1])
    assert not np.array_equal(grids[0], grids[-1])
    # An explicit target pose: the oldest frame's.
    oldest = mem.frames_in(tuple(states[0, [0, 1, 3]]), SPEC)
    for k in range(4):
        np.testing.assert_array_equal(oldest[k], grids[0])
    with pytest.raises(ValueError):
        mem.frames_in(spec=GridSpec(size_m=51.2))


def test_trees_ring_and_save(tmp_path):
    pyoctomap = pytest.importorskip("pyoctomap")
    from observenet.perception import Perception, PerceptionConfig

    per = Perception(SPEC, PerceptionConfig(backend="octomap"))
    mem = AugmentedMemory(2, 0.1)
    rng = np.random.default_rng(0)
    for i in range(3):
        pts = np.c_[rng.uniform(5, 30, (50, 2)), np.full(50, 1.0)]
        grid, tree = per.occupancy_with_octree(pts)
        np.testing.assert_array_equal(grid, per.occupancy(pts))
        mem.push(0.1 * i, grid, [i, 0, 0, 0], tree=tree)
    assert len(mem.trees) == 2 and mem.trees[-1] is tree
    paths = mem.save_trees(str(tmp_path / "trees"))
    assert [p.rsplit("/", 1)[1] for p in paths] == ["frame_000.bt", "frame_001.bt"]
    back = pyoctomap.OcTree(0.1)
    back.readBinary(paths[-1])
    assert back.getResolution() == pytest.approx(0.8) and back.getNumLeafNodes() > 0
    assert AugmentedMemory(2, 0.1).trees == []


def test_recent_in_gives_the_tick_before_the_newest_frame_in_its_ego_frame():
    """The lidar frames between kept frames (a motion prior over a 0.2 s gap): recent_in(2) is
    the grid pushed 2 ticks before the newest kept frame, warped into that frame's pose."""
    from observenet.perception import GridSpec

    spec = GridSpec()
    memory = AugmentedMemory(tau_i=2, frame_dt_s=0.5)
    grids = {}
    for i in range(11):  # 0.0 .. 1.0 s at 10 m/s along +x: kept at 0.0, 0.5, 1.0
        g = np.zeros((128, 128), np.uint8)
        g[10 + i, 20] = 1  # a marker cell that moves a row a tick (in its own ego frame)
        grids[i] = g
        memory.push(0.1 * i, g, [1.0 * i, 0.0, 10.0, 0.0])
        if i == 0:
            assert memory.recent_in(2, spec) is None  # nothing before the first frame
    recent = memory.recent_in(2, spec)  # the tick at 0.8 s, 2 m behind the 1.0 s pose
    rows, cols = np.nonzero(recent)
    r8, c8 = np.nonzero(grids[8])
    assert cols.tolist() == c8.tolist() and rows[0] == r8[0] + round(2.0 / spec.resolution_m)  # 2 m further back
    with pytest.raises(ValueError, match="gap_ticks=5"):
        memory.recent_in(5, spec)
    memory.reset()
    memory.push(0.0, grids[0], [0.0, 0.0, 0.0, 0.0])
    assert memory.recent_in(1, spec) is None
