"""The voxel stage in numpy: quantise points to cubic voxels, keep the unique ones.

The quantisation is the same arithmetic as OctoMap's ``coordToKeyChecked(double x, double y,
double z)`` at the finest depth, which ``OcTree.updateNode(x, y, z, ...)`` uses:
``floor(coordinate * (1 / resolution))`` in double precision. So the numpy backend and the
OcTree backend put every point in the same voxel, bit for bit. (``insertPointCloud`` goes
through a float32 ``Pointcloud`` instead, so a point within float32 rounding of a voxel face
may land in the neighbouring voxel there.)
"""

from __future__ import annotations

import numpy as np

KEY_BITS = 21  # per axis in a packed int64 key
KEY_OFFSET = 1 << (KEY_BITS - 1)  # keys in [-2^20, 2^20) per axis
_MASK = (1 << KEY_BITS) - 1


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) points -> (N, 3) int64 voxel indices; voxel ``k`` spans ``[k, k + 1) * voxel_m``."""
    p = np.asarray(points, dtype=np.float64)
    return np.floor(p * (1.0 / float(voxel_m))).astype(np.int64)


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices in [-2^20, 2^20) -> (N,) int64 packed keys (order-preserving
    per axis: x most significant)."""
    k = np.asarray(keys, dtype=np.int64) + KEY_OFFSET
    if k.size and (k.min() < 0 or k.max() > _MASK):
        raise ValueError(f"voxel indices must lie in [-{KEY_OFFSET}, {KEY_OFFSET}) to be packed")
    return (k[:, 0] << (2 * KEY_BITS)) | (k[:, 1] << KEY_BITS) | k[:, 2]


def unpack_keys(packed: np.ndarray) -> np.ndarray:
    """Inverse of ``pack_keys``: (N,) -> (N, 3) int64."""
    q = np.asarray(packed, dtype=np.int64)
    return np.stack([(q >> (2 * KEY_BITS)) & _MASK, (q >> KEY_BITS) & _MASK, q & _MASK], -1) - KEY_OFFSET


def occupied_voxels(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) int64 indices of the voxels that hold at least one of the points, unique and
    sorted (np.unique on packed keys)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return unpack_keys(np.unique(pack_keys(voxel_keys(pts, voxel_m))))


def voxel_centres(keys: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) voxel indices -> (M, 3) centres in metres."""
    return (np.asarray(keys, dtype=np.float64) + 0.5) * float(voxel_m)


def occupied_voxel_centres(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Centres (M, 3) of the occupied voxels: the voxel backend's output."""
    return voxel_centres(occupied_voxels(points, voxel_m), voxel_m)
