"""Ego-motion warping: re-express grids recorded at one pose in the ego frame of another.

A cell of the destination grid (ego frame at ``pose_to``) takes the value of the source cell
(ego frame at ``pose_from``) under the same world point: destination pixel -> ego_to metres ->
world -> ego_from metres -> source pixel, one 2x3 affine map for ``cv2.warpAffine`` with
``WARP_INVERSE_MAP``. Cells whose world point lies outside the source grid become 0.

Sign convention, worked out: if the ego turns left by 90 deg in place (pose_from = (0, 0, 0),
pose_to = (0, 0, pi/2)), an obstacle that was ahead (+x) ends up on the ego's right (-y).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from .grid import GridSpec, _check_pose, pose_matrix

_CV_CHANNEL_LIMITS = (512, 128, 4)  # CV_CN_MAX: 512 in OpenCV 4, 128 in OpenCV 5
_CV_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


@functools.lru_cache(maxsize=1)
def cv_max_channels() -> int:
    """The most channels one ``cv2.warpAffine`` call takes in this OpenCV build (probed)."""
    m = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for n in _CV_CHANNEL_LIMITS:
        try:
            cv2.warpAffine(np.zeros((2, 2, n), np.uint8), m, (2, 2), flags=cv2.INTER_NEAREST)
            return n
        except cv2.error:
            continue
    return 1


def warp_matrix(pose_from, pose_to, spec: GridSpec) -> np.ndarray:
    """2x3 map from destination pixel (u, v) to source pixel, for WARP_INVERSE_MAP."""
    return warp_matrices(np.asarray(pose_from, np.float64).reshape(1, -1), pose_to, spec)[0]


def warp_matrices(poses_from: np.ndarray, pose_to, spec: GridSpec) -> np.ndarray:
    """(T, 3) poses -> (T, 2, 3): ``warp_matrix`` of each, as stacked products (the same
    operations in the same order for each matrix, one numpy call for all)."""
    from_world = np.linalg.inv(np.stack([pose_matrix(p) for p in poses_from]))
    m = spec.ego_to_pixel() @ from_world @ pose_matrix(pose_to) @ spec.pixel_to_ego()
    return m[:, :2]


# OpenCV 5 warps 1-, 3- and 4-channel images with a float32 SIMD kernel and other channel
# counts with a fixed-point one; the two disagree on near-tie cells (about 5e-4 of the cells of
# a grid under a rotation). So that a grid warps the same alone or in any batch, images of those
# channel counts get zero channels (1 -> 2, 3 -> 5, 4 -> 5) and every warp runs through the same kernel.
_PAD_CHANNELS = (1, 3, 4)


def _warp_hwc(img: np.ndarray, m: np.ndarray, interpolation: int) -> np.ndarray:
    """Warp an (H, W) or (H, W, C <= cv_max_channels() - 2) image, keeping its shape."""
    h, w = img.shape[:2]
    c = img.shape[2] if img.ndim == 3 else 1
    src = img.reshape(h, w, c)
    pad = 0
    while c + pad in _PAD_CHANNELS:
        pad += 1
    if pad:
        src = np.concatenate([src, np.zeros((h, w, pad), img.dtype)], -1)
    out = cv2.warpAffine(np.ascontiguousarray(src), m, (w, h), flags=interpolation | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.ascontiguousarray(out.reshape(h, w, -1)[..., :c]).reshape(img.shape)


def warp_grid(grid: np.ndarray, pose_from, pose_to, spec: GridSpec, *,
              interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
    """Re-express ``grid``, recorded in the ego frame at world pose ``pose_from = (x, y, phi)``,
    in the ego frame at ``pose_to``.

    grid: (H, W) or (C, H, W), H = W = ``spec.cells``; dtypes uint8, uint16, int16, float32,
    float64 and bool (warped as uint8); the output has the input's shape and dtype. Channels
    are warped together (as an H x W x C image, up to ``cv_max_channels() - 2`` per cv2 call:
    510 with OpenCV 4, 126 with OpenCV 5); a grid warps the same alone or in a stack.
    """
    _check_pose(pose_from)
    _check_pose(pose_to)
    g = _checked_grids(grid, (2, 3), "(H, W) or (C, H, W)", spec)
    return _warp_one(g, warp_matrix(pose_from, pose_to, spec), interpolation)


def _checked_grids(grids, ndims: tuple[int, ...], layout: str, spec: GridSpec) -> np.ndarray:
    g = np.asarray(grids)
    if g.ndim not in ndims or g.shape[-2:] != spec.shape:
        raise ValueError(f"grid must have shape {layout} with H = W = {spec.cells}, got {g.shape}")
    if g.dtype != np.bool_ and g.dtype.type not in _CV_DTYPES:
        raise ValueError(f"warp_grid supports dtypes {[d.__name__ for d in _CV_DTYPES]} and bool, got {g.dtype}")
    return g


def _warp_one(g: np.ndarray, m: np.ndarray, interpolation: int) -> np.ndarray:
    """A checked (H, W) or (C, H, W) grid through the 2x3 map ``m``."""
    dtype = g.dtype
    if dtype == np.bool_:
        g = g.view(np.uint8)
    if g.ndim == 2:
        out = _warp_hwc(np.ascontiguousarray(g), m, interpolation)
    elif g.shape[0] == 0:
        out = g.copy()
    else:
        hwc = np.ascontiguousarray(np.moveaxis(g, 0, -1))
        step = max(2, cv_max_channels() - 2)  # room for the padding channels
        parts = [_warp_hwc(np.ascontiguousarray(hwc[..., i:i + step]), m, interpolation)
                 for i in range(0, hwc.shape[-1], step)]
        out = np.ascontiguousarray(np.moveaxis(np.concatenate(parts, -1), -1, 0))
    return out.view(np.bool_) if dtype == np.bool_ else out


def warp_grids(grids: np.ndarray, poses_from: np.ndarray, pose_to, spec: GridSpec, *,
               interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
    """(T, H, W) or (T, C, H, W) grids, grid t recorded at ``poses_from[t] = (x, y, phi)`` ->
    the same shape, all in the ego frame at ``pose_to``: each exactly ``warp_grid`` of its own
    (tested). One cv2 call per frame (each has its own transform; a frame's C channels go
    together), none for a frame recorded at ``pose_to`` itself (the newest one of a window): its
    warp is the identity, to the cell, so it is copied."""
    g = _checked_grids(grids, (3, 4), "(T, H, W) or (T, C, H, W)", spec)
    poses = np.asarray(poses_from, dtype=np.float64)
    if poses.shape != (len(g), 3):
        raise ValueError(f"poses_from must have shape ({len(g)}, 3), got {poses.shape}")
    for bad in poses[~np.all(np.isfinite(poses), axis=1)][:1]:
        _check_pose(bad)  # raises, naming the pose
    to = _check_pose(pose_to)
    moved = ~np.all(poses == to, axis=1)
    out = np.empty_like(g)
    out[~moved] = g[~moved]  # the frames at pose_to stay as they are
    if moved.any():
        for t, m in zip(np.flatnonzero(moved), warp_matrices(poses[moved], to, spec)):  # over frames, not cells
            out[t] = _warp_one(g[t], m, interpolation)
    return out
