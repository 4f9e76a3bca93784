"""The OctoMap backend: the filtered cloud in a pyoctomap ``OcTree``, read back as the centres
of its occupied leaves.

pyoctomap is optional (``pip install pyoctomap``) and imported on first use. By default the
points are inserted as occupied measurements only (``updateNode(point, True)``, no ray casting):
the sensor origin of a sweep is not part of the perception input, and the occupied set is then
exactly the set of voxels holding a hit, so the grid equals the voxel backend's. With
``sensor_origin`` given, ``insertPointCloud`` also casts every ray and marks the traversed
voxels free; within one sweep OctoMap gives hits priority over misses, so the occupied leaves
are the same, but the tree holds the free space too (and insertion is slower).
"""

from __future__ import annotations

import numpy as np

INSTALL_HINT = "pip install pyoctomap"


def require_pyoctomap():
    """The pyoctomap module, or an ImportError that says how to install it."""
    try:
        import pyoctomap  # noqa: PLC0415 - optional dependency, imported lazily
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(f"the 'octomap' perception backend needs pyoctomap: {INSTALL_HINT} "
                          f"(or use PerceptionConfig(backend='voxel'))") from exc
    return pyoctomap


def build_octree(points: np.ndarray, voxel_m: float, sensor_origin: np.ndarray | None = None):
    """A new ``pyoctomap.OcTree`` of leaf size ``voxel_m`` holding the (N, 3) points as hits.

    sensor_origin: None inserts hits only; a point (3,) casts rays from it (free space too).
    """
    pyoctomap = require_pyoctomap()
    tree = pyoctomap.OcTree(float(voxel_m))
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(pts) == 0:
        return tree
    if sensor_origin is None:
        # lazy_eval: no pruning while inserting, inner nodes updated once afterwards.
        tree.updateNodes(pts.tolist(), True, lazy_eval=True)
        tree.updateInnerOccupancy()
    else:
        origin = np.asarray(sensor_origin, dtype=np.float64).reshape(3)
        tree.insertPointCloud(pts, origin, max_range=-1.0)
    return tree


def occupied_leaf_centres(tree) -> np.ndarray:
    """(M, 3) centres of the finest-resolution voxels inside occupied leaves.

    The binding offers no array read-out, so the leaves come from its leaf iterator (one
    Cython call per leaf, a few hundred leaves per sweep at 0.8 m); pruned leaves (2^d voxels
    on a side) are expanded to their voxel centres with numpy.
    """
    res = float(tree.getResolution())
    leaves = [(*it.getCoordinate(), it.getSize()) for it in tree.begin_leafs()
              if tree.isNodeOccupied(it)]
    if not leaves:
        return np.zeros((0, 3))
    arr = np.asarray(leaves, dtype=np.float64)
    centres, sizes = arr[:, :3], np.maximum(1, np.round(arr[:, 3] / res).astype(np.int64))
    out = [centres[sizes == 1]]
    for n in np.unique(sizes[sizes > 1]):
        offs = (np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
                - (n - 1) / 2.0) * res
        out.append((centres[sizes == n][:, None, :] + offs[None]).reshape(-1, 3))
    return np.concatenate(out)
