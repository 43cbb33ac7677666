"""Between two knots of an image column, a surface standing on the road.

In each column ``ground`` makes inverse depth linear in the row between consecutive knots: exact on a
flat road, a blend across the foot of anything standing on it. Where the lower knot lies on frame
t's road plane and the upper one is clearly nearer than the road would be at its row, the column
between them is taken for a vertical surface at the upper knot's depth, down to the row where the road
comes nearer, and road below it: inverse depth = max(the upper knot's, the road's line through the
lower knot). Right for walls, cars, poles and trunks; wrong on ground that rises beside the road
(banks, vegetation), where the linear blend is nearer the truth. A single frame cannot tell which of
the two a drive has; the points of other frames can (:func:`geoservice.depth.accumulated_depth.
standing_fits_better`, measured in docs/geometry.md#standing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.geometry.plane import fit_plane
from geoservice.geometry.projection import backproject

# A return within this of the road plane is on the road, metres (KITTI's HDL-64 ranges to ~2 cm; a road
# is flat to a few cm over the 20 m its nearest rings span). The plane is fitted to half of it.
ROAD_TOLERANCE_M = 0.1
# The lower knot is on the road: its inverse depth within this (relative) of the plane's at its pixel.
ROAD_AGREE = 0.1
# The upper knot stands: at least this (relative) nearer than the road's line through the lower knot.
NEARER = 0.1


@dataclass(frozen=True)
class Road:
    """Frame t's road: the plane n . X = offset of the camera frame (unit n, metres), seen through
    the intrinsics K (3, 3). Its inverse depth is affine in the pixel."""

    normal: np.ndarray
    offset: float
    K: np.ndarray

    def inverse_depth(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Inverse depth (1/m) of the plane at pixels (u, v), any matching shapes; <= 0 where the pixel's
        ray does not meet it in front of the camera (above the horizon)."""
        (fx, _, cx), (_, fy, cy) = self.K[0], self.K[1]
        n = self.normal
        return (n[0] * (np.asarray(u) - cx) / fx + n[1] * (np.asarray(v) - cy) / fy + n[2]) / self.offset

    @property
    def row_slope(self) -> float:
        """d(inverse depth)/d(row), 1/(m px): > 0 for a road below the camera."""
        return float(self.normal[1] / (self.K[1, 1] * self.offset))


def fit_road(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> Road | None:
    """The plane most of the returns ((M, 2) pixels, (M,) metres) lie on, or None for fewer than 3."""
    plane = fit_plane(backproject(K, uv, z), ROAD_TOLERANCE_M / 2)
    return None if plane is None else Road(plane[0], plane[1], np.asarray(K, dtype=np.float64))


def stand_on_road(inv: np.ndarray, y: np.ndarray, rows: np.ndarray, invs: np.ndarray, road: Road) -> np.ndarray:
    """``inv`` (H, W) float64, inverse depth linear between the knots ((R, W) rows, increasing per column,
    and their inverse depths; rows ``y`` (H,)), with every segment whose lower knot is on ``road`` and whose
    upper knot stands (:data:`NEARER`) replaced by the standing surface. A new array."""
    s = road.row_slope
    out = inv.copy()
    if s <= 0:
        return out
    cols = np.arange(rows.shape[1], dtype=np.float64)
    for r in range(len(rows) - 1):
        x0, x1, q0, q1 = rows[r], rows[r + 1], invs[r], invs[r + 1]
        line_at_top = q1 + s * (x0 - x1)
        stands = (x1 > x0) & (q1 >= q0) & (q0 - line_at_top >= NEARER * q0) & \
            (np.abs(q1 - road.inverse_depth(cols, x1)) <= ROAD_AGREE * q1)
        if not stands.any():
            continue
        band = slice(*np.searchsorted(y, [x0[stands].min(), x1[stands].max()], side="left"))
        Y = y[band, None]
        inside = stands & (x0 <= Y) & (x1 > Y)
        out[band] = np.where(inside, np.maximum(q0, q1 + s * (Y - x1)), out[band])
    return out
