"""Classical completion of scattered returns: frame t's own rings plus the rings of other frames moved
into it (:mod:`geoservice.depth.accumulate`).

The ``ground`` completion of :mod:`geoservice.depth.completion` generalised: every (source frame,
ring) is a curve across the image; frame t's own rings are held at their ends, as there, so that
every column has its knots, while another frame's ring only counts where it has points (within
``max_gap`` px of one), since holding it past its end would invent depth. In each column, inverse
depth is linear in the row between consecutive knots (exact for a flat road), constant above the top
knot, and below the lowest it goes on along the road's slope of frame t's two lowest own rings. With
no other frame's points this is exactly ``ground``. Given frame t's road, a segment between knots can
instead be a surface standing on it (:mod:`geoservice.depth.standing`).
"""

from __future__ import annotations

import numpy as np

from geoservice.depth.completion import column_interp, ring_profiles
from geoservice.depth.standing import Road, fit_road, stand_on_road

# Another frame's ring is not interpolated across a gap wider than this between its points, px at the
# KITTI image's width (a 4-beam ring's points lie ~3 px apart; gaps are where something hid it).
MAX_GAP_PX = 12.0


def partial_profiles(uv: np.ndarray, z: np.ndarray, groups: np.ndarray, width: int,
                     max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """(G, W) float64 row and inverse depth of every group's curve in every column, NaN where the
    group has no point within ``max_gap`` px on both sides (outside its ends, across its gaps)."""
    cols = np.arange(width, dtype=np.float64)
    ids = np.unique(groups)
    rows = np.full((len(ids), width), np.nan)
    invs = np.full((len(ids), width), np.nan)
    for k, g in enumerate(ids):
        sel = groups == g
        order = np.argsort(uv[sel, 0], kind="stable")
        u, v, inv = uv[sel, 0][order], uv[sel, 1][order], 1.0 / z[sel][order]
        nxt = np.searchsorted(u, cols, side="left")
        inside = (nxt > 0) & (nxt < len(u))
        gap = np.where(inside, u[np.minimum(nxt, len(u) - 1)] - u[np.maximum(nxt - 1, 0)], np.inf)
        exact = np.isin(cols, u)   # a column on a point is covered whatever its neighbours
        ok = (inside & (gap <= max_gap)) | exact
        rows[k, ok] = np.interp(cols[ok], u, v)
        invs[k, ok] = np.interp(cols[ok], u, inv)
    return rows, invs


def _compact(rows: np.ndarray, invs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the valid knots sorted by row, the missing ones after them as copies of the last
    (zero-length segments that :func:`column_interp` never selects)."""
    key = np.where(np.isfinite(rows), rows, np.inf)
    order = np.argsort(key, axis=0, kind="stable")
    rows, invs = np.take_along_axis(rows, order, 0), np.take_along_axis(invs, order, 0)
    valid = np.isfinite(rows)
    last = np.maximum(valid.sum(axis=0) - 1, 0)                      # every column has an own ring
    pad = ~valid
    r_last = np.take_along_axis(rows, last[None, :], 0)
    i_last = np.take_along_axis(invs, last[None, :], 0)
    return np.where(pad, r_last, rows), np.where(pad, i_last, invs)


def complete_scattered(uv: np.ndarray, z: np.ndarray, rings: np.ndarray, source: np.ndarray, own: np.ndarray,
                       size: tuple[int, int], ground: bool = True, max_gap: float = MAX_GAP_PX,
                       road: Road | None = None) -> np.ndarray:
    """Dense (H, W) float32 metres from scattered returns: (M, 2) sub-pixel coordinates in an image of
    ``size`` = (W, H), (M,) camera depths (metres), ring ids and source frames, and the (M,) mask of
    frame t's own returns. ``ground``: the road's slope below the lowest knot (else held there, as
    ``rings``); ``road``: surfaces standing on it between the knots (:mod:`geoservice.depth.standing`),
    else linear there. All zeros without own returns."""
    w, h = size
    uv, z = np.asarray(uv, dtype=np.float64), np.asarray(z, dtype=np.float64)
    ok = np.isfinite(z) & (z > 0)
    uv, z, rings, source, own = uv[ok], z[ok], np.asarray(rings)[ok], np.asarray(source)[ok], np.asarray(own)[ok]
    out = np.zeros((h, w), dtype=np.float32)
    if not own.any():
        return out
    own_rows, own_invs = ring_profiles(uv[own], z[own], rings[own], w)          # held at their ends
    rows, invs = own_rows, own_invs
    if (~own).any():
        groups = source[~own].astype(np.int64) * 1000 + rings[~own].astype(np.int64)
        r_o, i_o = partial_profiles(uv[~own], z[~own], groups, w, max_gap * w / 1242.0)
        rows, invs = _compact(np.concatenate([own_rows, r_o]), np.concatenate([own_invs, i_o]))
    y = np.arange(h, dtype=np.float64)
    inv = column_interp(y, rows, invs)
    if road is not None:
        inv = stand_on_road(inv, y, rows, invs, road)
    if ground and len(own_rows) > 1:
        # Below the lowest knot: the road's slope in inverse depth of the two lowest own rings.
        dv = own_rows[-1] - own_rows[-2]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(dv > 1e-6, (own_invs[-1] - own_invs[-2]) / dv, 0.0)
        below = (slope > 0) & (y[:, None] > rows[-1])
        inv = np.where(below, invs[-1] + slope * (y[:, None] - rows[-1]), inv)
    out[:] = 1.0 / inv
    return out


def complete_standing(uv: np.ndarray, z: np.ndarray, rings: np.ndarray, size: tuple[int, int], K: np.ndarray,
                      source: np.ndarray | None = None, own: np.ndarray | None = None) -> np.ndarray:
    """:func:`complete_scattered` (``ground``) with surfaces standing, in every column, on the road that
    frame t's own returns lie on (intrinsics ``K`` of an image of ``size``): not chosen by other frames'
    points (:func:`geoservice.depth.accumulated_depth.chosen_road`), so for a network's prior or a
    comparison, not a method. ``source`` / ``own`` default to one frame, all its own returns."""
    n = len(z)
    source = np.zeros(n, np.int64) if source is None else source
    own = np.ones(n, bool) if own is None else own
    road = fit_road(K, np.asarray(uv)[own], np.asarray(z, np.float64)[own])
    return complete_scattered(uv, z, rings, source, own, size, road=road)
