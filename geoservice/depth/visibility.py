"""Which moved returns frame t can see: two geometric tests on the points in frame t's image.

- ``sandwiched`` (occlusion): a point seen from another viewpoint is hidden behind nearer geometry
  of frame t when nearer points lie both above and below it in its column band. A z-buffer, even
  one over a window, lets background through the gaps between a few rings (an object between two
  rings has no point at the background point's pixel); an object that spans the point's row from
  above and below does not. Ground nearer below a point is not enough (the road is nearer below
  everything), so both sides are needed.
- ``own_conflict`` (moving objects, bad poses): frame t's own returns are what frame t sees; a moved
  point whose neighbourhood holds own returns, none of them at its depth, contradicts them.
- ``near_depth_edge`` (object boundaries): a point moved from another viewpoint lands a pixel or two
  off (pose, timing, the LiDAR's parallax), which at an object's boundary is the other side of it;
  ``above_top_ring`` the same at the top of an object, where frame t has no return to show the edge.

Each takes (M, 2) sub-pixel coordinates and (M,) depths in metres and answers (M,) bool.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from geoservice.geometry.projection import pixel_indices


@dataclass(frozen=True)
class VisibilityParams:
    """sandwich_cols: half-width of the column band of the occlusion test, px; sandwich_rows: how far
    above and below it looks, px (about the gap between two of 4 rings in a KITTI image: 85 px);
    nearer: a point is nearer when its depth is below (1 - nearer) times the tested point's;
    conflict_cols, conflict_rows: half-sizes of the neighbourhood of the own-return test, px;
    agree: the relative depth difference within which two points agree; ego_agree: the closer agreement
    of an unmoved point with frame t's own returns that :func:`moves_with_ego` asks, within
    ``conflict_cols`` x ``ego_rows`` (taller: the vehicle's pitch moves a ring's row by a few px from
    frame to frame); edge_cols: half-width of the row segment of frame t's own completion in which a
    jump by more than edge_jump (relative) makes a depth edge; edge_px: half-size of the window in which a
    point of any frame whose depth differs by more than edge_spread (relative) makes one; top_nearer:
    how much nearer than frame t's top ring a point above it must be to be an object's top lifted over
    its edge. All px at the image's size."""

    sandwich_cols: float = 2.0
    sandwich_rows: float = 90.0
    nearer: float = 0.1
    conflict_cols: float = 3.0
    conflict_rows: float = 6.0
    agree: float = 0.1
    ego_agree: float = 0.03
    ego_rows: float = 12.0
    edge_cols: int = 5
    edge_jump: float = 0.1
    edge_px: float = 5.0
    edge_spread: float = 0.2
    top_nearer: float = 0.1


def _band_pairs(uv: np.ndarray, tested: np.ndarray, others: np.ndarray, half_cols: float,
                test: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """(len(tested),) result of ``test(i, j)`` (a (n, m) bool of tested indices i against ``others``
    indices j, reduced by the caller) over the pairs whose columns are within ``half_cols``: the
    others sorted by column, each chunk of tested points compared with the others of its band only."""
    out = np.zeros(len(tested), dtype=bool)
    if not len(tested) or not len(others):
        return out
    order = others[np.argsort(uv[others, 0], kind="stable")]
    cols = uv[order, 0]
    by_col = np.argsort(uv[tested, 0], kind="stable")
    for chunk in np.array_split(by_col, max(1, len(by_col) // 256)):
        if not len(chunk):
            continue
        i = tested[chunk]
        lo = np.searchsorted(cols, uv[i, 0].min() - half_cols, side="left")
        hi = np.searchsorted(cols, uv[i, 0].max() + half_cols, side="right")
        j = order[lo:hi]
        if len(j):
            out[chunk] = test(i, j)
    return out


def sandwiched(uv: np.ndarray, z: np.ndarray, tested: np.ndarray, params: VisibilityParams) -> np.ndarray:
    """(M,) bool: the ``tested`` points (a bool mask) with a point nearer by ``params.nearer`` both above
    and below them within the column band; every point may hide another."""
    idx = np.nonzero(tested)[0]

    def test(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        du = np.abs(uv[j, 0][None, :] - uv[i, 0][:, None]) <= params.sandwich_cols
        dv = uv[j, 1][None, :] - uv[i, 1][:, None]
        near = du & (z[j][None, :] < z[i][:, None] * (1.0 - params.nearer)) & (np.abs(dv) <= params.sandwich_rows)
        return (near & (dv < 0)).any(axis=1) & (near & (dv > 0)).any(axis=1)

    out = np.zeros(len(z), dtype=bool)
    out[idx] = _band_pairs(uv, idx, np.arange(len(z)), params.sandwich_cols, test)
    return out


def own_conflict(uv: np.ndarray, z: np.ndarray, tested: np.ndarray, own: np.ndarray,
                 params: VisibilityParams) -> np.ndarray:
    """(M,) bool: the ``tested`` points with own returns (the ``own`` mask) in their neighbourhood and
    none of them within ``params.agree`` of their depth."""
    idx, own_idx = np.nonzero(tested)[0], np.nonzero(own)[0]

    def test(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        near = (np.abs(uv[j, 0][None, :] - uv[i, 0][:, None]) <= params.conflict_cols) & \
               (np.abs(uv[j, 1][None, :] - uv[i, 1][:, None]) <= params.conflict_rows)
        agrees = np.abs(z[j][None, :] - z[i][:, None]) <= params.agree * z[i][:, None]
        return near.any(axis=1) & ~(near & agrees).any(axis=1)

    out = np.zeros(len(z), dtype=bool)
    out[idx] = _band_pairs(uv, idx, own_idx, params.conflict_cols, test)
    return out



def moves_with_ego(uv: np.ndarray, z: np.ndarray, uv_src: np.ndarray, z_src: np.ndarray, tested: np.ndarray,
                   own: np.ndarray, exempt: np.ndarray, params: VisibilityParams) -> np.ndarray:
    """(M,) bool: the ``tested`` points of an object that moved with the ego vehicle (a car ahead in
    traffic): left where they were measured in their own camera (``uv_src``, ``z_src``), they coincide
    with frame t's own returns (the ``own`` mask), and moving them with the ego motion moved them by
    more than that agreement. ``exempt``: (M,) the points this cannot judge, those on frame t's road,
    which looks the same from every frame of a straight drive.

    uv, z: the points moved into frame t; uv_src, z_src: where their own frame measured them."""
    idx = np.nonzero(tested & ~exempt & np.all(np.isfinite(uv_src), axis=1))[0]
    own_idx = np.nonzero(own)[0]
    # The unmoved points after the moved ones in one array, so that the own returns keep their indices.
    both_uv = np.concatenate([uv, uv_src[idx]])
    both_z = np.concatenate([z, z_src[idx]])
    unmoved = len(z) + np.arange(len(idx))

    def test(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        near = (np.abs(both_uv[j, 0][None, :] - both_uv[i, 0][:, None]) <= params.conflict_cols) & \
               (np.abs(both_uv[j, 1][None, :] - both_uv[i, 1][:, None]) <= params.ego_rows)
        same = np.abs(both_z[j][None, :] - both_z[i][:, None]) <= params.ego_agree * both_z[i][:, None]
        return (near & same).any(axis=1)

    coincide = _band_pairs(both_uv, unmoved, own_idx, params.conflict_cols, test)
    moved_far = np.abs(z[idx] - z_src[idx]) > 2 * params.ego_agree * z_src[idx]
    out = np.zeros(len(z), dtype=bool)
    out[idx] = coincide & moved_far
    return out


def near_depth_edge(uv: np.ndarray, z: np.ndarray, tested: np.ndarray, own_dense: np.ndarray,
                    params: VisibilityParams) -> np.ndarray:
    """(M,) bool: the ``tested`` points near a depth edge, where a point a pixel or two off is on the
    wrong side of an object's boundary: frame t's own completion ``own_dense`` ((H, W) metres, 0 =
    none) jumps by more than ``params.edge_jump`` within ``params.edge_cols`` of the point's pixel in
    its row and the rows beside it (an object's side between the rings), or a point of any frame
    within ``params.edge_px`` differs from it by more than ``params.edge_spread`` (a boundary the
    points themselves show)."""
    kernel = np.ones((3, 2 * params.edge_cols + 1), np.uint8)   # its row and the rows above and below
    valid = own_dense > 0
    highest = cv2.dilate(np.where(valid, own_dense, 0).astype(np.float32), kernel)
    lowest = cv2.erode(np.where(valid, own_dense, np.inf).astype(np.float32), kernel)
    h, w = own_dense.shape
    cols, rows = pixel_indices(uv)
    cols, rows = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    jump = highest[rows, cols] > (1.0 + params.edge_jump) * lowest[rows, cols]
    idx = np.nonzero(tested)[0]

    def test(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        near = (np.abs(uv[j, 0][None, :] - uv[i, 0][:, None]) <= params.edge_px) & \
               (np.abs(uv[j, 1][None, :] - uv[i, 1][:, None]) <= params.edge_px)
        ratio = 1.0 + params.edge_spread
        apart = (z[j][None, :] * ratio < z[i][:, None]) | (z[j][None, :] > z[i][:, None] * ratio)
        return (near & apart).any(axis=1)

    out = np.zeros(len(z), dtype=bool)
    out[idx] = _band_pairs(uv, idx, np.arange(len(z)), params.edge_px, test)
    return tested & (out | jump)


def above_top_ring(uv: np.ndarray, z: np.ndarray, tested: np.ndarray, top: np.ndarray,
                   params: VisibilityParams) -> np.ndarray:
    """(M,) bool: the ``tested`` points above frame t's top ring (``top``: the mask of its returns)
    and nearer by more than ``params.top_nearer`` than the top ring's return nearest their column:
    the top of a nearer object (a car's roof) seen from another viewpoint and lifted a pixel or two
    over its edge, where frame t sees what lies behind it. Nothing above the top ring tells frame t's
    edge there, so :func:`near_depth_edge` cannot."""
    out = np.zeros(len(z), dtype=bool)
    if top.sum() < 2:
        return out
    order = np.argsort(uv[top, 0], kind="stable")
    cols, rows, depth = uv[top, 0][order], uv[top, 1][order], z[top][order]
    idx = np.nonzero(tested)[0]
    u = uv[idx, 0]
    right = np.clip(np.searchsorted(cols, u), 1, len(cols) - 1)
    nearest = np.where(np.abs(cols[right - 1] - u) <= np.abs(cols[right] - u), right - 1, right)
    above = uv[idx, 1] < np.interp(u, cols, rows)
    out[idx] = above & (z[idx] < (1.0 - params.top_nearer) * depth[nearest])
    return out
