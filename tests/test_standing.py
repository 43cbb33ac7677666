"""Surfaces standing on the road between the knots of a column (geoservice.depth.standing), and the
choice between them and the linear blend that the other frames' points make
(geoservice.depth.accumulated_depth.standing_fits_better), on constructed geometry with exact depth:
a camera 1.65 m above a flat road, a wall across the road ahead, rings as a LiDAR would draw them."""

from __future__ import annotations

import numpy as np
import pytest

from geoservice.depth.accumulate import MovedReturns
from geoservice.depth.accumulated_depth import complete_accumulated, standing_fits_better
from geoservice.depth.scattered import complete_scattered
from geoservice.depth.standing import Road, fit_road

K = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])
SIZE = (1242, 375)
HEIGHT = 1.65                    # the camera above the road, metres (camera y points down)
WALL_Z, WALL_X = 12.0, 4.0       # a wall across the road at 12 m, from x = -4 to 4 m
ROAD_RINGS_Z = (7.0, 5.0)        # two rings on the road, nearer than the wall's foot


def project(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = X @ K.T
    return x[:, :2] / x[:, 2:], X[:, 2]


def ring(points_x: np.ndarray, y: float, z: np.ndarray) -> np.ndarray:
    return np.stack([points_x, np.full_like(points_x, y), z], axis=1)


def true_depth() -> np.ndarray:
    """(H, W) metres: the wall where its columns see it above its foot, else the road (0 above the
    horizon outside the wall)."""
    u, v = np.meshgrid(np.arange(SIZE[0], dtype=np.float64), np.arange(SIZE[1], dtype=np.float64))
    with np.errstate(divide="ignore"):
        road = np.where(v > K[1, 2], HEIGHT * K[1, 1] / (v - K[1, 2]), 0.0)
    x_at_wall = (u - K[0, 2]) / K[0, 0] * WALL_Z
    sees_wall = (np.abs(x_at_wall) < WALL_X) & ((road == 0) | (road > WALL_Z))
    return np.where(sees_wall, WALL_Z, road)


def scene_returns(wall_ring: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uv, z, ring of the rings: one on the wall at the camera's height (if ``wall_ring``, else on the
    road at 10 m), two on the road; each ring 400 points across the view."""
    xs = np.linspace(-1.0, 1.0, 400)
    parts = [ring(xs * WALL_X * 0.98, 0.0, np.full(400, WALL_Z)) if wall_ring else
             ring(xs * 6.0, HEIGHT, np.full(400, 10.0))]
    parts += [ring(xs * 0.5 * z, HEIGHT, np.full(400, z)) for z in ROAD_RINGS_Z]
    uv, z = project(np.concatenate(parts))
    return uv, z, np.repeat(np.arange(3), 400)


def columns_between(uv: np.ndarray, rings: np.ndarray) -> tuple[slice, slice]:
    """Rows strictly between the wall ring and the first road ring, in columns all three rings span."""
    lo = max(uv[rings == r, 0].min() for r in range(3))
    hi = min(uv[rings == r, 0].max() for r in range(3))
    top, bottom = uv[rings == 0, 1].max(), uv[rings == 1, 1].min()
    return slice(int(np.ceil(top)) + 1, int(bottom)), slice(int(np.ceil(lo)) + 2, int(hi) - 2)


def complete(uv, z, rings, road) -> np.ndarray:
    n = len(z)
    return complete_scattered(uv, z, rings, np.zeros(n, np.int64), np.ones(n, bool), SIZE, road=road)


def test_the_road_is_the_plane_below_the_camera() -> None:
    uv, z, _ = scene_returns()
    road = fit_road(K, uv, z)
    assert road is not None
    assert np.abs(np.abs(road.normal) - [0, 1, 0]).max() < 1e-9 and abs(abs(road.offset) - HEIGHT) < 1e-9
    v = np.array([200.0, 300.0])
    np.testing.assert_allclose(road.inverse_depth(np.array([609.6, 100.0]), v), (v - K[1, 2]) / (HEIGHT * K[1, 1]))
    assert road.row_slope == pytest.approx(1 / (HEIGHT * K[1, 1]))


def test_a_wall_on_the_road_is_exact_standing_and_blended_linear() -> None:
    uv, z, rings = scene_returns()
    rows, cols = columns_between(uv, rings)
    truth = true_depth()[rows, cols]
    standing = complete(uv, z, rings, fit_road(K, uv, z))[rows, cols]
    linear = complete(uv, z, rings, None)[rows, cols]
    # Both the wall above its foot and the road below it: exact to float32.
    assert (truth == WALL_Z).mean() > 0.3 and (truth < WALL_Z).mean() > 0.3
    np.testing.assert_allclose(standing, truth, rtol=1e-5)
    assert np.max(np.abs(linear - truth) / truth) > 0.2


def test_a_segment_with_both_knots_on_the_road_stays_linear() -> None:
    uv, z, rings = scene_returns(wall_ring=False)
    np.testing.assert_array_equal(complete(uv, z, rings, fit_road(K, uv, z)), complete(uv, z, rings, None))


def test_an_upper_knot_a_little_nearer_than_the_road_stays_linear() -> None:
    """A ring 5 % nearer than the road at its pixels (a kerb, a low bank) is no standing surface."""
    uv, z, rings = scene_returns(wall_ring=False)
    z = np.where(rings == 0, z / 1.05, z)
    np.testing.assert_array_equal(complete(uv, z, rings, fit_road(K, uv, z)), complete(uv, z, rings, None))


def test_a_lower_knot_off_the_road_stays_linear() -> None:
    """Below the wall, a ring on something 0.6 m above the road (a bumper): the wall does not stand on
    it (the bumper itself stands on the road, down to the ring below)."""
    xs = np.linspace(-1.0, 1.0, 400)
    uv, z = project(np.concatenate([ring(xs * WALL_X * 0.98, 0.0, np.full(400, WALL_Z)),
                                    ring(xs * 3.0, HEIGHT - 0.6, np.full(400, 7.0)),
                                    ring(xs * 2.5, HEIGHT, np.full(400, 5.0))]))
    rings = np.repeat(np.arange(3), 400)
    road = Road(np.array([0.0, 1.0, 0.0]), HEIGHT, K)
    rows, cols = columns_between(uv, rings)
    np.testing.assert_array_equal(complete(uv, z, rings, road)[rows, cols], complete(uv, z, rings, None)[rows, cols])


def moved(uv, z, rings, own) -> MovedReturns:
    source = np.where(own, 0, 1)
    return MovedReturns(uv, z, rings.astype(np.int16), source, uv, z, 0)


@pytest.mark.parametrize("truth", ["wall", "slope"])
def test_the_other_frames_points_choose_how_the_column_goes(truth: str) -> None:
    """Points of another frame between the rings: on the standing wall, the completion stands it; on a
    surface that, like a bank beside a road, recedes linearly in inverse depth between the knots, not."""
    uv, z, rings = scene_returns()
    rows, cols = columns_between(uv, rings)
    v = np.arange(rows.start, rows.stop, 4, dtype=np.float64)
    u = np.arange(cols.start, cols.stop, 40, dtype=np.float64)
    U, V = (a.ravel() for a in np.meshgrid(u, v))
    if truth == "wall":
        zo = true_depth()[V.astype(int), U.astype(int)]
    else:                            # exactly what the linear blend says: the surface it describes
        zo = complete(uv, z, rings, None)[V.astype(int), U.astype(int)].astype(np.float64)
    own = np.r_[np.ones(len(z), bool), np.zeros(len(zo), bool)]
    returns = moved(np.r_[uv, np.stack([U, V], 1)], np.r_[z, zo], np.r_[rings, np.full(len(zo), 9)], own)
    stands = standing_fits_better(returns, SIZE, fit_road(K, uv, z))
    assert stands == (truth == "wall")
    # And complete_accumulated follows the choice, with the other frame's points as knots.
    got = complete_accumulated(returns, SIZE, "ground", K)
    road = fit_road(K, uv, z) if stands else None
    want = complete_scattered(returns.uv, returns.z, returns.rings, returns.source, returns.own, SIZE, road=road)
    np.testing.assert_array_equal(got, want)


def test_too_few_other_points_choose_nothing() -> None:
    uv, z, rings = scene_returns()
    road = fit_road(K, uv, z)
    assert not standing_fits_better(moved(uv, z, rings, np.ones(len(z), bool)), SIZE, road)
    assert not standing_fits_better(moved(uv, z, rings, np.ones(len(z), bool)), SIZE, None)
