"""The lidar-grid object tracker (observenet.perception.tracking) and its predictor."""

from __future__ import annotations

import numpy as np
import pytest

from observenet.memory import AugmentedMemory
from observenet.perception import GridSpec
from observenet.perception.tracking import TrackerConfig, extrapolate, find_objects, step_tracks
from observenet.predictors import TrackedConstantVelocity

SPEC = GridSpec()
CFG = TrackerConfig()


def grid_of(points_xy) -> np.ndarray:
    g = np.zeros(SPEC.shape, np.uint8)
    r, c = SPEC.xy_to_cell(np.asarray(points_xy, float).reshape(-1, 2))
    keep = SPEC.inside(r, c)
    g[r[keep], c[keep]] = 1
    return g


def face(x_m: float, y_m: float = 0.0) -> np.ndarray:
    """The 2 m face of a car, across the road at ``x_m`` ahead."""
    return np.stack([np.full(3, x_m), y_m + np.array([-0.8, 0.0, 0.8])], -1)


KERB = np.stack([np.arange(-40.0, 40.0, 0.4), np.full(200, -3.0)], -1)  # 80 m along the road, 3 m right


def test_groups_split_layout_from_vehicles_and_static_cells_join_no_group():
    objects = find_objects(grid_of(np.concatenate([face(30.0, 1.5), KERB])), SPEC)
    assert len(objects.centroids) == 2
    vehicle = int(np.argmin(objects.extent_m))
    assert objects.extent_m[vehicle] == pytest.approx(np.hypot(0.8, 3 * 0.8), abs=0.01)  # 1 x 3 cells
    assert objects.centroids[vehicle] == pytest.approx([30.0, 1.5], abs=0.5)
    assert objects.extent_m.max() > CFG.max_extent_m  # the kerb: layout
    # with the kerb in the frame before, its cells are static and only the car is grouped
    objects = find_objects(grid_of(np.concatenate([face(30.0, 1.5), KERB])), SPEC, before=grid_of(KERB))
    assert len(objects.centroids) == 1 and (objects.labels == -1).sum() == (grid_of(KERB) > 0).sum()


def drive_face(speed_mps: float, ticks: int, y_of=lambda t: 0.0, static=None):
    """An oncoming face at 40 m closing at ``speed_mps`` seen every 0.1 s by a standing ego."""
    tracks, objects, index = (), None, None
    for i in range(ticks):
        t = 0.1 * i
        pts = face(40.0 - speed_mps * t, y_of(t))
        if static is not None:
            pts = np.concatenate([pts, static])
        objects = find_objects(grid_of(pts), SPEC, before=None if static is None else grid_of(static))
        tracks, index = step_tracks(tracks, objects, np.zeros(3), t, CFG)
    return tracks, objects, index


def test_a_closing_car_is_tracked_at_its_speed_and_carried_on_with_its_body_behind_its_face():
    tracks, objects, index = drive_face(20.0, 8)
    car = tracks[index[0]]
    assert car.updates == 8 and car.mean[2:] == pytest.approx([-20.0, 0.0], abs=1.0)
    # at 0.7 s the face is at 26 m; 1 s later at 6 m, and the body reaches back from it, away from the ego
    out = extrapolate(objects, tracks, index, 0.0, np.array([1.0]), SPEC, CFG)[0]
    xy = SPEC.cell_to_xy(*np.nonzero(out))
    assert xy[:, 0].min() == pytest.approx(6.0, abs=1.2)
    assert xy[:, 0].max() - xy[:, 0].min() == pytest.approx(CFG.body_length_m - SPEC.resolution_m, abs=0.9)
    assert np.abs(xy[:, 1]).max() <= 1.2 + 1e-9  # across the road as wide as the face


def test_a_leader_s_body_is_completed_ahead_of_its_rear():
    tracks, objects, index = drive_face(-5.0, 8)  # a face moving away: the rear of a leader
    out = extrapolate(objects, tracks, index, 0.0, np.array([0.5]), SPEC, CFG)[0]
    xy = SPEC.cell_to_xy(*np.nonzero(out))
    rear = 40.0 + 5.0 * 0.7 + 5.0 * 0.5
    assert xy[:, 0].min() == pytest.approx(rear, abs=1.2) and xy[:, 0].max() > rear + 3.0


def test_a_lateral_swerve_is_carried_on_and_a_car_beside_a_kerb_stays_tracked():
    tracks, objects, index = drive_face(10.0, 10, y_of=lambda t: -2.0 * t)  # drifting right at 2 m/s
    assert tracks[index[0]].mean[2:] == pytest.approx([-10.0, -2.0], abs=0.8)
    # within a cell of the kerb, a car is grouped with it unless the kerb is known static
    lane = lambda t: -1.2  # noqa: E731
    merged = find_objects(grid_of(np.concatenate([face(30.0, -1.2), KERB])), SPEC)
    assert len(merged.centroids) == 1 and merged.extent_m[0] > CFG.max_extent_m
    tracks, objects, index = drive_face(10.0, 10, y_of=lane, static=KERB)
    car = tracks[index[int(np.argmin(np.abs(objects.centroids[:, 0] - 31.0)))]]
    assert car.updates == 10 and car.mean[2] == pytest.approx(-10.0, abs=0.8)


def test_a_new_or_slow_track_stays_in_place():
    tracks, objects, index = drive_face(20.0, CFG.min_updates - 1)
    out = extrapolate(objects, tracks, index, 0.0, np.array([1.0]), SPEC, CFG)[0]
    assert (out == grid_of(face(40.0 - 20.0 * 0.1 * (CFG.min_updates - 2)))).all()
    with pytest.raises(ValueError, match="gate_m"):
        TrackerConfig(gate_m=0.0)


def test_the_predictor_tracks_across_ticks_resets_and_refuses_going_back_in_time():
    pred = TrackedConstantVelocity(tau_i=2, frame_dt_s=0.5, horizon_s=1.0)
    memory = AugmentedMemory(2, 0.5)
    outs = []
    for i in range(5, 12):  # as the closed loop fills it: every tick of the last 0.5 s, the newest a frame
        memory.reset()
        for j in range(i - 5, i + 1):
            memory.push(0.1 * j, grid_of(face(40.0 - 2.0 * j)), np.zeros(4))
        outs.append(pred.predict(memory, np.zeros((2, 2))))
    assert pred.tracks and max(tr.updates for tr in pred.tracks) == 7  # ticks 0.5-1.1 s
    again = pred.predict(memory, np.zeros((2, 2)))  # the same tick: the same tracks and grids
    assert max(tr.updates for tr in pred.tracks) == 7 and (again.grids == outs[-1].grids).all()
    ahead = SPEC.cell_to_xy(*np.nonzero(outs[-1].grids[0]))[:, 0].min()
    assert ahead == pytest.approx(40.0 - 20.0 * 1.1 - 20.0 * 0.5, abs=1.2)  # face at 18 m, 0.5 s on
    memory.reset()
    memory.push(0.0, grid_of(face(40.0)), np.zeros(4))
    memory.push(0.5, grid_of(face(30.0)), np.zeros(4))
    with pytest.raises(ValueError, match="reset"):
        pred.predict(memory, np.zeros((2, 2)))
    pred.reset(None)
    assert pred.predict(memory, np.zeros((2, 2))).grids.shape == (2, *SPEC.shape) and len(pred.tracks) == 1
    # a car standing where it stood 0.5 s before is static: no track, and it stays in place
    memory.push(1.0, grid_of(face(30.0)), np.zeros(4))
    still = pred.predict(memory, np.zeros((2, 2)))
    assert (still.grids == grid_of(face(30.0))[None]).all()


def test_a_car_touching_a_roadside_object_keeps_its_own_centroid_and_velocity():
    # An oncoming face at 7 m/s in the ego's lane; from the fourth tick on, a roadside object of
    # 3 x 2 cells (not in the frame before it: no static layer) lies one empty cell right of its
    # right end, so that the dilation joins them. The joint group's centroid lies 1.9 m right of
    # the face; measured by the cells near the track, the lateral velocity stays near the truth's
    # 0, measured by the joint centroid it does not.
    post = np.array([[x, y] for x in (0.0, 0.8, 1.6) for y in (-2.4, -3.2)])

    def track(config):
        tracks, index = (), None
        for i in range(12):
            t = 0.1 * i
            x = 40.0 - 7.0 * t
            pts = face(x) if i < 3 else np.concatenate([face(x), post + [x, 0.0]])
            objects = find_objects(grid_of(pts), SPEC)
            tracks, index = step_tracks(tracks, objects, np.zeros(3), t, config)
        return tracks[index[0]]

    near = track(CFG)
    joint = track(TrackerConfig(measure_radius_m=0.0, gate_m=3.5))
    assert abs(near.mean[3]) < 0.5 and near.mean[2] == pytest.approx(-7.0, abs=1.0)
    assert abs(joint.mean[3]) > 1.0  # the jump to the joint centroid, read as a swerve
