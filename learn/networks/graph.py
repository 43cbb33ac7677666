"""Point graphs for ACMNet, in plain torch ops: sparse points of a depth map and their k nearest neighbours.

The k-NN search is a chunked brute force: distances from a block of query points to every point,
blocks sized so that a block's distance matrix stays under a fixed number of elements. Memory stays
bounded for tens of thousands of points (a 64-beam scan at full resolution), where one N x N matrix
would not fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

# Elements of one block of the distance computation (x 3 coordinates, float32): ~100 MB.
BLOCK_ELEMENTS = 8_000_000


def knn(points: Tensor, batch: Tensor, k: int, block_elements: int = BLOCK_ELEMENTS) -> tuple[Tensor, Tensor]:
    """The k nearest other points of every point within its own batch element.

    points: (N, 3) float, metres; batch: (N,) int64, the batch element of each point.
    Returns idx (N, k) int64 into ``points``, nearest first, and valid (N, k) bool: False where the
    batch element has fewer than k + 1 points (idx is then the point itself).

    The candidates are the points and k sentinels of no batch element (infinitely far from every
    query), so there are always k candidates and no shape depends on N: the same code runs eagerly,
    compiled and exported to ONNX (where N is only known at run time; there it is one block).
    """
    n = points.shape[0]
    candidates = torch.cat([points, points.new_zeros(k, 3)])
    candidate_batch = torch.cat([batch, batch.new_full((k,), -1)])
    if torch.compiler.is_exporting():
        return _nearest(points, batch, 0, candidates, candidate_batch, k)
    rows = max(1, block_elements // (3 * (n + k)))
    blocks = [_nearest(points[start:start + rows], batch[start:start + rows], start, candidates, candidate_batch, k)
              for start in range(0, n, rows)]
    if not blocks:
        return _nearest(points, batch, 0, candidates, candidate_batch, k)
    return torch.cat([b[0] for b in blocks]), torch.cat([b[1] for b in blocks])


def _nearest(query: Tensor, query_batch: Tensor, first: int, candidates: Tensor, candidate_batch: Tensor, k: int
             ) -> tuple[Tensor, Tensor]:
    """:func:`knn` of the queries ``first``, ``first + 1``, ... (rows of ``candidates``) among ``candidates``."""
    d2 = (query[:, None, :] - candidates[None, :, :]).pow(2).sum(-1)                 # (rows, N + k)
    own = torch.arange(query.shape[0], device=query.device) + first
    excluded = (query_batch[:, None] != candidate_batch[None, :]) | (
        own[:, None] == torch.arange(candidates.shape[0], device=query.device)[None, :])
    dist, nearest = d2.masked_fill(excluded, float("inf")).topk(k, dim=1, largest=False)
    ok = torch.isfinite(dist)
    return torch.where(ok, nearest, own[:, None]), ok


@dataclass(frozen=True)
class PointGraph:
    """The sparse points of one scale and their k-NN graph.

    cells: (M,) int64 flat index of each point's cell in a (B, h, w) map; xyz: (M, 3) camera
    coordinates, metres; neighbours: (M, k) int64 into the points; valid: (M, k) bool;
    map_cells: h x w, the cells of one sample's map.
    """

    cells: Tensor
    xyz: Tensor
    neighbours: Tensor
    valid: Tensor
    map_cells: int

    def to(self, device: torch.device | str, non_blocking: bool = False) -> PointGraph:
        return PointGraph(*(t.to(device, non_blocking=non_blocking) for t in (self.cells, self.xyz, self.neighbours,
                                                                      self.valid)), self.map_cells)

    @property
    def offsets(self) -> Tensor:
        """(M, k, 3) neighbour minus point, metres (0 for invalid neighbours)."""
        d = self.xyz[self.neighbours] - self.xyz[:, None, :]
        return d * self.valid[..., None]


def pooled_points(sparse_depth: Tensor, K: Tensor, stride: int) -> tuple[Tensor, Tensor, Tensor]:
    """The points of a sparse depth map max-pooled by ``stride``, back-projected at their own pixels.

    sparse_depth: (B, 1, H, W) metres, 0 = none; K: (B, 3, 3) intrinsics at (H, W).
    Returns cells (M,) int64 flat index into (B, H / stride, W / stride), batch (M,) int64 the batch
    element of each, and xyz (M, 3) metres, camera frame: the pooled return (the farthest of its cell,
    as ACMNet's max-pooling) back-projected from the full-resolution pixel it came from.
    """
    b, _, _, w = sparse_depth.shape
    pooled, where = F.max_pool2d(sparse_depth, stride, stride, return_indices=True)
    pooled, where = pooled.flatten(), where.flatten()          # where: flat index into the (H, W) map
    cells = torch.nonzero(pooled > 0).squeeze(1)
    z = pooled[cells]
    cell_batch = torch.div(cells, pooled.numel() // b, rounding_mode="floor")
    pix = where[cells]
    v = torch.div(pix, w, rounding_mode="floor").to(z.dtype)
    u = (pix % w).to(z.dtype)
    Kb = K[cell_batch]
    x = (u - Kb[:, 0, 2]) * z / Kb[:, 0, 0]
    y = (v - Kb[:, 1, 2]) * z / Kb[:, 1, 1]
    return cells, cell_batch, torch.stack([x, y, z], dim=1)


def point_graph(sparse_depth: Tensor, K: Tensor, stride: int, k: int) -> PointGraph:
    """:func:`pooled_points` at ``stride`` and their k-NN graph (:func:`knn`)."""
    cells, batch, xyz = pooled_points(sparse_depth, K, stride)
    neighbours, valid = knn(xyz, batch, k)
    h, w = sparse_depth.shape[-2:]
    return PointGraph(cells, xyz, neighbours, valid, (h // stride) * (w // stride))


def batch_graphs(samples: list[list[PointGraph]]) -> list[PointGraph]:
    """One graph per stride for a batch, from each sample's graphs (indices local to the sample): each
    sample's cells offset by the maps before it, its neighbours by the points before it. The order is
    the batch's, sample by sample, as :func:`point_graph`'s."""
    out = []
    for s in range(len(samples[0])):
        graphs = [sample[s] for sample in samples]
        cells_per = graphs[0].map_cells
        firsts = [0]
        for g in graphs[:-1]:
            firsts.append(firsts[-1] + g.cells.shape[0])
        out.append(PointGraph(
            cells=torch.cat([g.cells + b * cells_per for b, g in enumerate(graphs)]),
            xyz=torch.cat([g.xyz for g in graphs]),
            neighbours=torch.cat([g.neighbours + first for g, first in zip(graphs, firsts, strict=True)]),
            valid=torch.cat([g.valid for g in graphs]), map_cells=cells_per))
    return out
