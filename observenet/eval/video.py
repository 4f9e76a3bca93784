"""One MP4 per episode: an ego-centred top view of what the driver saw and planned, tick by tick.

``render_frame`` draws one frame (BGR, uint8) in the grid's image convention scaled up by
``scale`` (``GridSpec``: row 0 is the front edge, so +x, forward, points up, and +y, left, is
to the left):

  current occupancy     white (probabilities in grey) on black
  predicted grids       alpha-blended over it, coloured by frame index from near (magenta) to
                        far (yellow): each cell takes the probability-weighted mean colour of
                        its frames and an opacity of its largest probability
  DWA candidates        thin grey polylines
  reference path        blue
  chosen plan           thick green
  ego                   its body rectangle (cyan) at the origin
  text                  one line at the top left (tick time, speed, driver)

``EpisodeVideo`` wraps a driver (``sim_pybullet.runner.Driver``): each ``act`` calls the
driver's ``act_with_diagnostics``, renders a frame from the tick's ``TickDiagnostics``
(``observenet.drivers``; a driver without diagnostics, e.g. ``reference``, gives an empty frame)
and writes it with ``cv2.VideoWriter`` (``mp4v``). Rendering happens inside ``act``, so ``run_episode``'s
``EpisodeLog.tick_s`` includes it; ``EpisodeVideo.overhead_s`` holds its per-tick cost
(render + encode) for those who want to subtract it, and the driver's own
``stats.stage_ms['tick']`` does not include it.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ..drivers import DriverWrapper, TickDiagnostics
from ..dynamics import VehicleLimits
from ..perception import GridSpec

# BGR colours
PLAN_BGR = (0, 255, 0)
PATH_BGR = (255, 96, 0)
CANDIDATE_BGR = (110, 110, 110)
EGO_BGR = (255, 255, 0)
TEXT_BGR = (255, 255, 255)
UNKNOWN_GREY = 48  # NaN cells of the current grid

PREDICTED_MIN = 0.05  # predicted probabilities below this leave a cell untouched
PREDICTED_ALPHA = 0.75  # opacity of a cell predicted with probability 1
_COLORMAP = cv2.COLORMAP_PLASMA
_COLORMAP_RANGE = (90, 245)  # near .. far, within the colormap's 0..255 (magenta .. yellow)

_SHIFT = 4  # sub-pixel bits of the drawn polylines
_MAX_PX = float(1 << 20)  # far points are clipped here (int32-safe with the shift)


def frame_colours(n_frames: int) -> np.ndarray:
    """(K, 3) uint8 BGR colours of predicted frames 1..K, near to far."""
    if n_frames <= 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = _COLORMAP_RANGE
    ramp = np.linspace(lo, hi, n_frames).round().astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(ramp, _COLORMAP).reshape(n_frames, 3)


def metres_to_pixels(xy: np.ndarray, spec: GridSpec, scale: int) -> np.ndarray:
    """(..., 2) ego-frame metres -> (..., 2) continuous pixel (u, v) of a frame ``scale`` times
    the grid: cell (r, c) covers pixel columns ``[c scale, (c+1) scale)`` and rows likewise, so
    its centre is at ``((c + 0.5) scale - 0.5, (r + 0.5) scale - 0.5)``."""
    xy = np.asarray(xy, dtype=np.float64)
    m = spec.ego_to_pixel()
    u = m[0, 1] * xy[..., 1] + m[0, 2]  # u = -y / res + ...
    v = m[1, 0] * xy[..., 0] + m[1, 2]  # v = -x / res + ...
    return (np.stack([u, v], -1) + 0.5) * scale - 0.5


def _fixed_point(px: np.ndarray) -> np.ndarray:
    """Continuous pixels -> int32 with ``_SHIFT`` fractional bits (non-finite -> far away)."""
    px = np.clip(np.nan_to_num(px, nan=-_MAX_PX, posinf=_MAX_PX, neginf=-_MAX_PX), -_MAX_PX, _MAX_PX)
    return np.round(px * (1 << _SHIFT)).astype(np.int32)


def _polylines(img, lines, colour, thickness, line_type=cv2.LINE_AA) -> None:
    """Draw (N, P, 2) or a list of (P_i, 2) pixel polylines in one cv2.polylines call."""
    pts = [_fixed_point(p).reshape(-1, 1, 2) for p in lines if len(p) >= 2]
    if pts:
        cv2.polylines(img, pts, False, colour, thickness, line_type, _SHIFT)


def _xy_of(obj) -> np.ndarray | None:
    """(N, 2) positions of a Trajectory, an (N, >=2) array or None."""
    if obj is None:
        return None
    a = np.asarray(getattr(obj, "states", obj), dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 2:
        raise ValueError(f"expected (N, >=2) positions, got shape {a.shape}")
    return a[:, :2]


def _base_image(grid: np.ndarray, spec: GridSpec, predicted) -> np.ndarray:
    """(H, W, 3) uint8 at cell resolution: occupancy, then the predicted overlay."""
    g = np.asarray(grid, dtype=np.float32)
    if g.shape != spec.shape:
        raise ValueError(f"grid must have shape {spec.shape}, got {g.shape}")
    grey = np.where(np.isnan(g), UNKNOWN_GREY / 255.0, np.clip(g, 0.0, 1.0))
    img = np.repeat((grey * 255.0)[..., None], 3, axis=-1)  # float (H, W, 3)
    if predicted is not None:
        p = np.asarray(predicted, dtype=np.float32)
        if p.ndim == 2:
            p = p[None]
        if p.ndim != 3 or p.shape[1:] != spec.shape:
            raise ValueError(f"predicted must have shape (K, {spec.shape[0]}, {spec.shape[1]}), got {p.shape}")
        if len(p):
            w = np.clip(np.nan_to_num(p, nan=0.0), 0.0, 1.0)
            w = np.where(w >= PREDICTED_MIN, w, 0.0)  # (K, H, W)
            total = w.sum(axis=0)  # (H, W)
            colours = frame_colours(len(p)).astype(np.float32)  # (K, 3)
            mean = np.einsum("khw,kc->hwc", w, colours) / np.maximum(total, 1e-12)[..., None]
            alpha = (PREDICTED_ALPHA * w.max(axis=0))[..., None]  # 0 where nothing is predicted
            img = img * (1.0 - alpha) + mean * alpha
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _ego_corners(limits: VehicleLimits) -> np.ndarray:
    """(4, 2) ego-frame corners of the body box."""
    c, hl, hw = limits.centre_offset_m, limits.length_m / 2, limits.width_m / 2
    return np.array([[c + hl, hw], [c + hl, -hw], [c - hl, -hw], [c - hl, hw]])


def render_frame(grid: np.ndarray, spec: GridSpec = GridSpec(), *, predicted: np.ndarray | None = None,
                 candidates: np.ndarray | None = None, plan=None, path: np.ndarray | None = None,
                 scale: int = 4, text: str | None = None,
                 limits: VehicleLimits | None = None) -> np.ndarray:
    """(H * scale, W * scale, 3) uint8 BGR top view of one tick (see the module docstring).

    grid: (H, W) current occupancy ({0, 1} or probabilities; NaN drawn dark grey).
    predicted: (K, H, W) predicted grids (probabilities), frame 1 the nearest in time.
    candidates: (S, T+1, >=2) ego-frame candidate states (x, y first).
    plan: the chosen plan, a ``Trajectory`` or (N, >=2) ego-frame states.
    path: (M, 2) ego-frame reference path.
    limits: the ego's body box (default ``VehicleLimits()``).
    """
    scale = int(scale)
    if scale < 1:
        raise ValueError(f"scale must be an integer >= 1, got {scale}")
    base = _base_image(grid, spec, predicted)
    h, w = spec.shape
    img = cv2.resize(base, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST) if scale > 1 else base.copy()

    thin = 1
    thick = max(2, int(round(0.75 * scale)))
    if candidates is not None:
        c = np.asarray(candidates, dtype=np.float64)
        if c.ndim != 3 or c.shape[-1] < 2:
            raise ValueError(f"candidates must have shape (S, T+1, >=2), got {c.shape}")
        if len(c):
            _polylines(img, metres_to_pixels(c[..., :2], spec, scale), CANDIDATE_BGR, thin, cv2.LINE_8)
    path_xy = _xy_of(path)
    if path_xy is not None:
        _polylines(img, [metres_to_pixels(path_xy, spec, scale)], PATH_BGR, max(1, thick - 1))
    plan_xy = _xy_of(plan)
    if plan_xy is not None:
        _polylines(img, [metres_to_pixels(plan_xy, spec, scale)], PLAN_BGR, thick)
    corners = metres_to_pixels(_ego_corners(limits or VehicleLimits()), spec, scale)
    cv2.polylines(img, [_fixed_point(corners).reshape(-1, 1, 2)], True, EGO_BGR, max(1, scale // 3),
                  cv2.LINE_AA, _SHIFT)
    if text:
        font_scale = float(np.clip(0.125 * scale, 0.3, 1.0))
        org = (4, 4 + int(round(22 * font_scale)))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, TEXT_BGR, 1, cv2.LINE_AA)
    return img


class VideoWriterError(OSError):
    """The video file could not be opened for writing."""


class EpisodeVideo(DriverWrapper):
    """A ``Driver`` that drives with ``driver`` and films it: one frame per ``act``.

    path: the .mp4 to write (its folder is created); spec: the drivers' grid (default
    ``driver.grid``); fps: frames per second (10 = real time at the 0.1 s control tick).
    One video per episode: make a new EpisodeVideo for the next one. ``close()`` (or leaving
    the ``with`` block) finishes the file. Other attributes (``stats``, ``limits``, ``grid``...)
    are the wrapped driver's.
    """

    def __init__(self, driver, path, spec: GridSpec | None = None, fps: float = 10, *, scale: int = 4):
        self._writer = None
        super().__init__(driver)
        self.path = Path(path)
        self.spec = spec if spec is not None else getattr(driver, "grid", GridSpec())
        self.scale = int(scale)
        self.fps = float(fps)
        self.n_frames = 0
        self.overhead_s: list[float] = []  # per tick: render + encode
        h, w = self.spec.shape
        self.frame_size = (w * self.scale, h * self.scale)  # (width, height)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VideoWriterError(f"cannot create the folder of the video {self.path}: {exc}") from exc
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self.frame_size)
        if not self._writer.isOpened():
            self._writer = None
            raise VideoWriterError(f"cv2.VideoWriter could not open {self.path} for writing "
                                   f"(mp4v, {self.fps:g} fps, {self.frame_size[0]}x{self.frame_size[1]}); "
                                   "check the path, its extension (.mp4) and OpenCV's FFMPEG support")

    # -- the Driver protocol ---------------------------------------------------------------------
    def act_with_diagnostics(self, observation):
        """The wrapped driver's tick, filmed: (its command, its diagnostics)."""
        command, diagnostics = super().act_with_diagnostics(observation)
        t0 = time.perf_counter()
        self.write(self.render(diagnostics, observation))
        self.overhead_s.append(time.perf_counter() - t0)
        return command, diagnostics

    # -- frames ----------------------------------------------------------------------------------
    def render(self, diagnostics: TickDiagnostics, observation=None) -> np.ndarray:
        """The frame of one tick of the wrapped driver."""
        d = self.driver
        grid = diagnostics.grid
        if grid is None:
            grid = np.full(self.spec.shape, np.nan, np.float32)
        pred = diagnostics.prediction
        text = None
        if observation is not None:
            text = f"t={observation.t_s:5.1f}s  v={observation.ego.v_mps:4.1f}m/s  {d.name}"
            if diagnostics.pass_phase:
                text += f"  {diagnostics.pass_phase.replace('_', ' ')}"
        return render_frame(grid, self.spec, predicted=None if pred is None else pred.grids,
                            candidates=diagnostics.candidates, plan=diagnostics.plan, path=diagnostics.path,
                            scale=self.scale, text=text, limits=getattr(d, "limits", None))

    def write(self, frame: np.ndarray) -> None:
        if self._writer is None:
            raise VideoWriterError(f"the video {self.path} is closed")
        if frame.shape != (self.frame_size[1], self.frame_size[0], 3) or frame.dtype != np.uint8:
            raise ValueError(f"a frame must be ({self.frame_size[1]}, {self.frame_size[0]}, 3) uint8, "
                             f"got {frame.shape} {frame.dtype}")
        self._writer.write(frame)
        self.n_frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    @property
    def stats(self):
        return self.driver.stats


__all__ = ["EpisodeVideo", "VideoWriterError", "frame_colours", "metres_to_pixels", "render_frame"]
