"""Projection, z-buffer, back-projection and resizing against closed forms."""

from __future__ import annotations

import numpy as np

from geoservice.geometry.projection import (
    backproject,
    project,
    sparse_depth_from_camera_points,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 120.0], [0.0, 0.0, 1.0]])


def test_project_and_backproject_round_trip():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-5, 5, 100), rng.uniform(-2, 2, 100), rng.uniform(1, 50, 100)]
    uv, z = project(K, X)
    np.testing.assert_allclose(uv[:, 0], 500 * X[:, 0] / X[:, 2] + 320)
    np.testing.assert_allclose(uv[:, 1], 480 * X[:, 1] / X[:, 2] + 120)
    np.testing.assert_allclose(backproject(K, uv, z), X, atol=1e-9)


def test_zbuffer_keeps_the_nearest_point_and_drops_the_rest():
    # two points on the same ray (same pixel), one behind the camera, one outside the image
    X = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 4.0], [0.0, 0.0, -3.0], [100.0, 0.0, 1.0], [0.2, 0.1, 5.0]])
    sd = sparse_depth_from_camera_points(X, K, (640, 240))
    assert sd.in_image == 3
    assert sorted(sd.index.tolist()) == [1, 4]
    assert sd.depth[120, 320] == 4.0
    assert sd.depth[130, 340] == 5.0  # u = 500*0.04+320 = 340, v = 480*0.02+120 = 129.6 -> row 130
    assert (sd.depth > 0).sum() == 2


def test_pixel_rounding_puts_pixel_centres_at_integers():
    X = np.array([[0.4999 * 10 / 500, 0.0, 10.0], [0.5001 * 10 / 500, 0.0, 10.0]])
    sd = sparse_depth_from_camera_points(X, K, (640, 240))
    assert sd.depth[120, 320] == 10.0 and sd.depth[120, 321] == 10.0
