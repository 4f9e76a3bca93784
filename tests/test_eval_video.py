"""Per-episode videos: frames drawn where the GridSpec says, and an MP4 written around a driver."""

import cv2
import numpy as np
import pytest

from observenet.data.generate import perception_ray_region
from observenet.drivers import DWADriver
from observenet.dynamics import VehicleLimits
from observenet.eval.video import PLAN_BGR, EpisodeVideo, VideoWriterError, frame_colours, render_frame
from observenet.perception import GridSpec, PerceptionConfig
from observenet.planning import Trajectory
from sim_pybullet.lidar import LidarConfig
from sim_pybullet.runner import Driver, ReferenceDriver, run_episode
from sim_pybullet.scenarios.base import empty_road

SPEC = GridSpec()
SCALE = 4


def cell_block(img, row, col, scale=SCALE):
    return img[row * scale:(row + 1) * scale, col * scale:(col + 1) * scale]


def green_mask(img):
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return (g > 200) & (b < 80) & (r < 80)


def test_plan_is_drawn_green_where_the_grid_spec_puts_it():
    grid = np.zeros(SPEC.shape, np.uint8)
    # 5 .. 10 m ahead, 4.4 m to the left: x = 10 m and y = 4.4 m are cell centres (row 51, col 58)
    x = np.linspace(5.0, 10.0, 11)
    plan = Trajectory(np.arange(11) * 0.1, np.c_[x, np.full(11, 4.4), np.full(11, 10.0), np.zeros(11)])
    img = render_frame(grid, SPEC, plan=plan, scale=SCALE)
    assert img.shape == (SPEC.cells * SCALE, SPEC.cells * SCALE, 3) and img.dtype == np.uint8

    rows, cols = SPEC.xy_to_cell(np.array([[10.0, 4.4]]))
    r, c = int(rows[0]), int(cols[0])
    assert (r, c) == (51, 58)  # ahead is up (row < 64), left is left (col < 64)
    # the cell's pixels, and the pixel at its centre, are plan green
    assert green_mask(cell_block(img, r, c)).any()
    v, u = (r + 0.5) * SCALE - 0.5, (c + 0.5) * SCALE - 0.5  # 205.5, 233.5
    assert green_mask(img[int(v):int(v) + 2, int(u):int(u) + 2]).all()
    assert tuple(img[int(v), int(u)]) == PLAN_BGR

    g_rows, g_cols = np.nonzero(green_mask(img))
    assert abs(g_rows.min() - v) <= 3  # the far end, x = 10 m
    v5 = (int(SPEC.xy_to_cell(np.array([[5.0, 4.4]]))[0][0]) + 0.5) * SCALE - 0.5
    assert abs(g_rows.max() - (v + (10.0 - 5.0) / SPEC.resolution_m * SCALE)) <= 3  # x = 5 m
    assert abs(v5 - (v + 25.0)) <= SCALE
    assert abs(g_cols.mean() - u) <= 0.5 and g_cols.max() - g_cols.min() <= 2 * SCALE  # a vertical line


def test_occupancy_is_white_and_ego_marker_at_the_origin():
    grid = np.zeros(SPEC.shape, np.uint8)
    grid[10, 20] = 1
    img = render_frame(grid, SPEC, scale=SCALE)
    assert np.all(cell_block(img, 10, 20) == 255)
    assert np.all(cell_block(img, 10, 21) == 0)
    # the rest of what is drawn is the ego's body box: 4.5 m x 2.32 m, its centre 1.3 m ahead
    # of the rear axle (VehicleLimits), pixel row v = (x_max - x) / res * scale - 0.5
    lim = VehicleLimits()
    front, rear = lim.centre_offset_m + lim.length_m / 2, lim.centre_offset_m - lim.length_m / 2
    px = lambda m: (SPEC.size_m / 2 - m) / SPEC.resolution_m * SCALE - 0.5  # noqa: E731
    lit = img.sum(-1) > 0
    lit[10 * SCALE:11 * SCALE, 20 * SCALE:21 * SCALE] = False
    rows, cols = np.nonzero(lit)
    assert abs(rows.min() - px(front)) <= 2 and abs(rows.max() - px(rear)) <= 2
    assert abs(cols.min() - px(lim.width_m / 2)) <= 2 and abs(cols.max() - px(-lim.width_m / 2)) <= 2


def test_predicted_overlay_changes_colour_only_on_predicted_cells():
    grid = np.zeros(SPEC.shape, np.uint8)
    grid[20:25, 30:35] = 1
    pred = np.zeros((3,) + SPEC.shape, np.float32)
    pred[0, 20:25, 30:35] = 0.9  # over an occupied cell
    pred[1, 40:42, 60:62] = 1.0
    pred[2, 5:7, 100:102] = 0.6
    plain = render_frame(grid, SPEC, scale=SCALE)
    over = render_frame(grid, SPEC, predicted=pred, scale=SCALE)
    predicted_cells = (pred > 0).any(0)
    changed = np.abs(over.astype(int) - plain.astype(int)).sum(-1) > 0
    cells_changed = changed.reshape(SPEC.cells, SCALE, SPEC.cells, SCALE).any(axis=(1, 3))
    assert np.array_equal(cells_changed & ~predicted_cells, np.zeros_like(predicted_cells))
    assert cells_changed[predicted_cells].all()
    # colour by frame index: frames 1 and 2 differ, and a cell of frame 2 tends to its colour
    colours = frame_colours(3).astype(int)
    assert len({tuple(c) for c in colours}) == 3
    px = cell_block(over, 40, 60)[1, 1].astype(int)
    assert np.abs(px - colours[1]).sum() < np.abs(px - colours[0]).sum()
    assert np.abs(px - colours[1]).sum() < np.abs(px - colours[2]).sum()


def test_candidates_grey_and_path_blue():
    grid = np.zeros(SPEC.shape, np.uint8)
    t = np.linspace(0.0, 20.0, 21)
    cands = np.stack([np.c_[t, np.full(21, y), np.zeros(21), np.zeros(21)] for y in (-8.4, 8.4)])  # cell centres
    path = np.c_[t, np.full(21, -12.4)]  # x = 0..20 m, 12.4 m to the right
    img = render_frame(grid, SPEC, candidates=cands, path=path, scale=SCALE)
    _, c_left = SPEC.xy_to_cell(np.array([[10.0, 8.4]]))
    r10, c_right = SPEC.xy_to_cell(np.array([[10.0, -8.4]]))
    for c in (c_left, c_right):
        px = cell_block(img, int(r10[0]), int(c[0])).reshape(-1, 3).astype(int)
        grey = px[(px.sum(-1) > 0)]
        assert len(grey) and np.all(np.ptp(grey, axis=-1) < 10)  # b == g == r
    _, c_path = SPEC.xy_to_cell(np.array([[10.0, -12.4]]))
    px = cell_block(img, int(r10[0]), int(c_path[0])).reshape(-1, 3).astype(int)
    assert np.any((px[:, 0] > 150) & (px[:, 2] < 50))  # blue


def test_render_frame_rejects_bad_shapes():
    with pytest.raises(ValueError):
        render_frame(np.zeros((10, 10)), SPEC)
    with pytest.raises(ValueError):
        render_frame(np.zeros(SPEC.shape), SPEC, predicted=np.zeros((2, 10, 10)))


LIDAR = LidarConfig(region=perception_ray_region(PerceptionConfig()))


class FilmedVideo(EpisodeVideo):
    """An EpisodeVideo that keeps the diagnostics of every frame it renders."""

    def render(self, diagnostics, observation=None):
        self.seen = getattr(self, "seen", []) + [diagnostics]
        return super().render(diagnostics, observation)


def test_episode_video_around_the_dwa_driver(tmp_path):
    driver = DWADriver()
    out = tmp_path / "videos" / "empty_road_dwa_seed000.mp4"
    with FilmedVideo(driver, out, driver.grid, fps=10) as video:
        assert isinstance(video, Driver)
        assert video.name == "dwa" and video.needs_lidar and video.stats is driver.stats
        with empty_road(episode_s=3.0) as sc:
            log = run_episode(sc, video, lidar_config=LIDAR, lidar_rng=np.random.default_rng(0), max_ticks=20)
        assert log.error is None and len(log.t_s) == 20 and log.driver == "dwa"
    assert video.n_frames == 20 and len(video.overhead_s) == 20
    # what a frame needs is the tick's diagnostics, returned by the driver with its command
    assert len(video.seen) == 20
    last = video.seen[-1]
    assert last.grid.shape == driver.grid.shape and last.phase == "dwa"
    assert last.candidates.ndim == 3 and last.candidates.shape[2] == 4
    assert last.path.ndim == 2 and last.path.shape[1] == 2
    assert last.plan is not None and last.prediction is None
    # the plan is one of the candidates (the chosen one)
    gap = np.abs(last.candidates[:, :, :2] - last.plan.states[None, :, :2]).max(axis=(1, 2))
    assert gap.min() < 1e-9

    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened()
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    frames = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames += 1
        last = frame
    cap.release()
    assert n == 20 and frames == 20 and (w, h) == (128 * 4, 128 * 4)
    assert last.shape == (512, 512, 3)
    # the plan (green) is visible ahead of the ego in the last frame, despite the compression
    ahead = last[100:256, 230:282].astype(int)
    assert np.any((ahead[..., 1] > 180) & (ahead[..., 0] < 100) & (ahead[..., 2] < 100))


def test_episode_video_films_a_driver_without_diagnostics(tmp_path):
    # the reference driver sees no grid and plans nothing: its frames are the unknown grid and the ego
    with FilmedVideo(ReferenceDriver(), tmp_path / "ref.mp4", SPEC, fps=10) as video:
        with empty_road(episode_s=3.0) as sc:
            log = run_episode(sc, video, max_ticks=5)
    assert log.error is None and video.n_frames == 5
    assert all(d.grid is None and d.plan is None and d.prediction is None for d in video.seen)
    frame = video.render(video.seen[-1])
    assert frame.shape == (SPEC.cells * 4, SPEC.cells * 4, 3) and np.all(frame[0, 0] == 48)  # UNKNOWN_GREY


def test_episode_video_names_the_path_it_cannot_open(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    bad = blocker / "ep.mp4"
    with pytest.raises(VideoWriterError, match="not_a_dir"):
        EpisodeVideo(DWADriver(), bad, GridSpec())
    with pytest.raises(VideoWriterError, match="ep.nope"):
        EpisodeVideo(DWADriver(), tmp_path / "ep.nope", GridSpec())
