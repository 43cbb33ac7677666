"""geoservice.depth.preview.depth_preview: the image, the LiDAR and the depth stacked, on one colour scale."""

from __future__ import annotations

import numpy as np

from geoservice.depth.preview import colourise_depth, depth_preview


def test_preview_stacks_image_lidar_and_depth_on_the_lidar_scale() -> None:
    h, w = 20, 30
    image = np.full((h, w, 3), 77, np.uint8)
    depth = np.full((h, w), 10.0, np.float32)
    depth[:, 15:] = 40.0
    sparse = np.zeros((h, w), np.float32)
    sparse[12, 3] = 10.0
    sparse[12, 25] = 40.0
    out = depth_preview(image, depth, sparse, 100.0)
    assert out.shape == (3 * h, w, 3) and out.dtype == np.uint8
    assert (out[:h] == image).all()
    lidar_row, depth_row = out[h:2 * h], out[2 * h:]
    # Each return drawn 3x3, nothing else; the same depth gets the same colour in both rows.
    lit = lidar_row.any(axis=2)
    assert lit.sum() == 18 and lit[11:14, 2:5].all() and lit[11:14, 24:27].all()
    assert (lidar_row[12, 3] == depth_row[5, 3]).all() and (lidar_row[12, 25] == depth_row[5, 25]).all()
    assert not (lidar_row[12, 3] == lidar_row[12, 25]).all()
    # Without LiDAR: image and depth only, the depth as colourise_depth draws it.
    out = depth_preview(image, depth, None, 100.0)
    assert out.shape == (2 * h, w, 3) and (out[h:] == colourise_depth(depth, 100.0)).all()
