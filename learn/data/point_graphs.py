"""ACMNet's point graphs of one sample, built in the data pipeline with NumPy and a SciPy k-d tree.

The same graphs as :func:`learn.networks.graph.point_graph` computes inside the network (the sparse
depth max-pooled by each stride, the farthest return of a cell back-projected from its own pixel with
the sample's K, the k nearest other points of each), for one sample at a time: a worker builds them
beside the rest of the sample, and :func:`learn.networks.graph.batch_graphs` stacks a batch's into the
network's index tensors. The back-projection is computed in float32 in the network's order of
operations, so the points are the network's bit for bit; the k-d tree searches them in float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from learn.networks.graph import PointGraph


def pooled_points(sparse_depth: np.ndarray, K: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 metres (0 = none), (3, 3) px at (H, W) -> cells (M,) int64, flat index into the
    (H / stride, W / stride) map, and xyz (M, 3) float32 metres, camera frame: each cell's largest
    return (the first of equal ones in row-major order, as ``max_pool2d``) back-projected from its pixel."""
    h, w = sparse_depth.shape
    if h % stride or w % stride:
        raise ValueError(f"a {w}x{h} map does not pool by {stride}")
    hs, ws = h // stride, w // stride
    windows = sparse_depth.reshape(hs, stride, ws, stride).transpose(0, 2, 1, 3).reshape(hs * ws, stride * stride)
    best = windows.argmax(axis=1)
    z = windows[np.arange(hs * ws), best]
    cells = np.flatnonzero(z > 0)
    z = z[cells].astype(np.float32)
    dy, dx = np.divmod(best[cells], stride)
    v = ((cells // ws) * stride + dy).astype(np.float32)
    u = ((cells % ws) * stride + dx).astype(np.float32)
    k32 = K.astype(np.float32)
    x = (u - k32[0, 2]) * z / k32[0, 0]
    y = (v - k32[1, 2]) * z / k32[1, 1]
    return cells.astype(np.int64), np.stack([x, y, z], axis=1)


def nearest_neighbours(xyz: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) points -> neighbours (M, k) int64, the k nearest other points of each, nearest first, and
    valid (M, k) bool: False where there are fewer than k other points (the index is then the point's own)."""
    m = xyz.shape[0]
    own = np.arange(m)
    if m == 0:
        return np.zeros((0, k), np.int64), np.zeros((0, k), bool)
    _, idx = cKDTree(xyz.astype(np.float64)).query(xyz.astype(np.float64), k=k + 1)
    idx = idx.reshape(m, k + 1)
    # Drop each point itself (the first, at distance 0, for distinct points), or else the farthest.
    drop = idx == own[:, None]
    drop[~drop.any(axis=1), -1] = True
    drop &= np.cumsum(drop, axis=1) == 1
    idx = idx[~drop].reshape(m, k)
    valid = idx < m                               # the tree answers m for a neighbour it does not have
    return np.where(valid, idx, own[:, None]).astype(np.int64), valid


def sample_graphs(sparse_depth: np.ndarray, K: np.ndarray, strides: Sequence[int], k: int) -> list[PointGraph]:
    """The :class:`PointGraph` of each stride for one sample: cells index its own (h, w) map and
    neighbours its own points (:func:`learn.networks.graph.batch_graphs` offsets them)."""
    graphs = []
    h, w = sparse_depth.shape
    for stride in strides:
        cells, xyz = pooled_points(sparse_depth, K, stride)
        neighbours, valid = nearest_neighbours(xyz, k)
        graphs.append(PointGraph(torch.from_numpy(cells), torch.from_numpy(xyz), torch.from_numpy(neighbours),
                                 torch.from_numpy(valid), (h // stride) * (w // stride)))
    return graphs
