"""The ``standing`` prior (learn.data.resize.prior_map): frame t's own ``ground`` completion with the
surfaces that stand on its road (geoservice.depth.standing) in every frame, given to a prior network
as its second LiDAR channel; on the constructed wall of tests/test_standing.py and a real frame."""

from __future__ import annotations

import numpy as np
import pytest
from test_standing import SIZE, K, columns_between, scene_returns, true_depth

from geoservice.depth.scattered import complete_scattered
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.depth.standing import fit_road
from geoservice.geometry.projection import resize_pixels, scale_intrinsics
from learn.checkpoint import Checkpoint, ModelSpec
from learn.config import load_config
from learn.data.resize import prior_map
from learn.deploy.inference import DepthPredictor


def test_the_standing_prior_is_exact_on_a_wall_and_the_ground_prior_is_not() -> None:
    uv, z, rings = scene_returns()
    rows, cols = columns_between(uv, rings)
    truth = true_depth()[rows, cols]
    standing = prior_map(uv, z, rings, SIZE, SIZE, "standing", K=K)[rows, cols]
    ground = prior_map(uv, z, rings, SIZE, SIZE, "ground")[rows, cols]
    np.testing.assert_allclose(standing, truth, rtol=1e-5)
    assert np.max(np.abs(ground - truth) / truth) > 0.2
    with pytest.raises(ValueError, match="intrinsics"):
        prior_map(uv, z, rings, SIZE, SIZE, "standing")


def test_at_the_network_size_it_is_the_standing_completion_of_the_moved_returns() -> None:
    uv, z, rings = scene_returns()
    new = (320, 96)
    Kn = scale_intrinsics(K, SIZE, new)
    got = prior_map(uv, z, rings, SIZE, new, "standing", K=Kn)
    moved = prior_map(uv, z, rings, SIZE, new, "ground")
    uvn = resize_pixels(uv, SIZE, new)
    want = complete_scattered(uvn, z, rings, np.zeros(len(z), np.int64), np.ones(len(z), bool), new,
                              road=fit_road(Kn, uvn, z))
    held = moved != complete_scattered(uvn, z, rings, np.zeros(len(z), np.int64), np.ones(len(z), bool), new)
    np.testing.assert_array_equal(got[~held], want[~held])          # the returns' own pixels hold their depth
    assert (got != moved).mean() > 0.05


def test_an_untrained_standing_checkpoint_predicts_its_prior_and_needs_the_intrinsics(real_drive) -> None:
    assert load_config(None, ["model.prior=standing"]).model.prior == "standing"
    spec = ModelSpec("monodepth2l", 18, 0.1, 100.0, 96, 320, 4, prior="standing", prior_bound=0.5)
    predictor = DepthPredictor.from_checkpoint(Checkpoint(spec, {}, spec.build().state_dict()))
    sd, _ = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))
    K_real = real_drive.calibration.K
    depth = predictor.predict(real_drive.image(10), sd, K_real)
    _, lidar, _ = predictor.inputs(real_drive.image(10), sd, K_real)
    Kn = scale_intrinsics(K_real, real_drive.calibration.image_size, (320, 96))
    np.testing.assert_array_equal(lidar[0, 1].numpy(), prior_map(sd.uv, sd.z, sd.rings,
                                                                   real_drive.calibration.image_size, (320, 96),
                                                                   "standing", K=Kn))
    assert not np.array_equal(lidar[0, 1].numpy(), prior_map(sd.uv, sd.z, sd.rings, real_drive.calibration.image_size,
                                                             (320, 96), "ground"))
    assert depth.shape == (375, 1242) and np.isfinite(depth).all()
    with pytest.raises(ValueError, match="intrinsics"):
        predictor.predict(real_drive.image(10), sd)
