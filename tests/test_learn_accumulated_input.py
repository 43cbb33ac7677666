"""The causal variant (data.input_accumulate: P): the network's LiDAR input holds frame t's beams with
the filtered beams of the P frames before it, and its prior is their scattered completion, in training,
validation and evaluate alike; one frame's LiDAR is refused with a clear error."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import exact_trajectory

from api.cli.main import main
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams, accumulated_returns
from geoservice.depth.scattered import complete_scattered
from geoservice.depth.sparsify import SparsifyParams
from geoservice.geometry.projection import resize_pixels, zbuffer
from geoservice.kitti.drive import open_drive
from geoservice.poses.drive_poses import drive_trajectory
from learn.checkpoint import ModelSpec, load_checkpoint
from learn.config import ConfigError, load_config
from learn.data.dataset import DatasetConfig, DepthDataset
from learn.deploy.inference import DepthPredictor
from learn.evaluation.accumulated_input import AccumulatedInputPredictor, input_params
from learn.training.trainer import dataset_config

SIZE = (96, 320)
CAUSAL = AccumulateParams.for_completion(Window(2, 0))


def _sample(drive, cache, tmp_path, frame: int, causal: bool):
    # One source frame after t, so that frame 0 (nothing before it) is a sample too.
    cfg = DatasetConfig(height=SIZE[0], width=SIZE[1], source_offsets=(1,), flip_prob=0.0, jitter=None,
                        cache_dir=str(tmp_path), prior="ground", input_accumulate=CAUSAL if causal else None)
    ds = DepthDataset([drive], cfg, samples=[(0, frame)], pose_cache=cache, train=False)
    return ds[0]


def test_the_causal_input_holds_the_past_frames_returns_and_their_scattered_completion(exact_cache,
                                                                                        tmp_path) -> None:
    drive, cache = exact_cache
    s = _sample(drive, cache, tmp_path, 3, True)
    plain = _sample(drive, cache, tmp_path / "plain", 3, False)
    acc = accumulated_returns(drive, 3, exact_trajectory(drive), CAUSAL, SparsifyParams(beams=4)).returns
    assert set(np.unique(acc.source)) == {1, 2, 3}           # frames before t only: what a stream has
    size, new = drive.calibration.image_size, SIZE[::-1]
    uv = resize_pixels(acc.uv, size, new)
    returns = zbuffer(uv, acc.z.astype(np.float32), new).depth
    np.testing.assert_array_equal(s.sparse_depth[0].numpy(), returns)
    assert (returns > 0).sum() > 1.5 * (plain.sparse_depth[0].numpy() > 0).sum()
    dense = complete_scattered(uv, acc.z, acc.rings, acc.source, acc.own, new, ground=True)
    np.testing.assert_allclose(s.prior[0].numpy(), np.where(returns > 0, returns, dense), rtol=1e-6)
    assert not np.allclose(s.prior[0].numpy(), plain.prior[0].numpy(), rtol=0.01)
    # Frame 0 has no frame before it: the input and the prior are the frame's own, to the bit.
    first, first_plain = _sample(drive, cache, tmp_path, 0, True), _sample(drive, cache, tmp_path / "plain", 0, False)
    np.testing.assert_array_equal(first.sparse_depth.numpy(), first_plain.sparse_depth.numpy())
    np.testing.assert_array_equal(first.prior.numpy(), first_plain.prior.numpy())


def test_the_config_and_the_spec_carry_the_causal_window() -> None:
    cfg = load_config("configs/cpu_recipe.yaml", ["data.input_accumulate=5"])
    spec = ModelSpec.of(cfg)
    assert spec.input_accumulate == 5 and input_params(spec) == AccumulateParams.for_completion(Window(5, 0))
    assert dataset_config(cfg).input_accumulate == dataset_config(cfg, train=False).input_accumulate
    assert ModelSpec.from_dict({k: v for k, v in spec.as_dict().items() if k != "input_accumulate"}
                               ).input_accumulate == 0          # a checkpoint of before: its frame's own beams
    with pytest.raises(ConfigError, match="input_accumulate"):
        load_config("configs/cpu_recipe.yaml", ["data.input_accumulate=5", "model.prior=nearest"])
    with pytest.raises(ConfigError, match="input_accumulate"):
        load_config("configs/cpu_recipe.yaml", ["data.input_accumulate=0"])


def test_a_causal_checkpoint_is_evaluated_on_its_window_and_refuses_one_frame(tiny_drive, tmp_path, capsys) -> None:
    run = tmp_path / "run"
    assert main(["train", "--config", "configs/cpu_recipe.yaml", "--drive", str(tiny_drive), "--workers", "1",
                 "--height", "64", "--width", "192", "--max-steps", "2", "--set", "data.batch_size=2",
                 "--set", "data.input_accumulate=2", "--out", str(run), "-q"]) == 0
    ckpt = run / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt).spec.input_accumulate == 2
    drive = open_drive(tiny_drive)
    predictor = DepthPredictor.load(ckpt)
    with pytest.raises(ValueError, match=r"those of the 2 frames before it .*lidartouch evaluate"):
        predictor.predict(drive.image(3), predictor.drive_lidar(drive, 3), drive.calibration.K)
    fed = AccumulatedInputPredictor(predictor, lambda d: drive_trajectory(d, "cache", run / "poses.sqlite"))
    depth = fed.predict_at(drive, 3)
    assert depth.shape == drive.image(3).shape[:2] and np.isfinite(depth).all() and (depth > 0).all()
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(ckpt), "--drive", str(tiny_drive), "--pose-cache",
                 str(run / "poses.sqlite"), "--json"]) == 0
    assert '"abs_rel"' in capsys.readouterr().out
    for where in (["--drive", str(tiny_drive)], ["--image", str(drive.image_path(3))]):
        assert main(["predict", "--checkpoint", str(ckpt), *where, "--out", str(tmp_path / "p")]) == 2
        assert "lidartouch evaluate feeds them" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_a_validation_drive_without_poses_fails_the_run_before_its_first_step(exact_cache, synthetic_drive) -> None:
    from geoservice.errors import DataError
    from learn.training.trainer import validation_poses

    drive, cache = exact_cache
    spec = ModelSpec("monodepth2l", 18, 0.1, 100.0, 64, 192, 4, prior="ground", prior_bound=0.5, input_accumulate=2)
    dataset = DepthDataset([drive], DatasetConfig(height=64, width=192), pose_cache=cache)
    poses_of = validation_poses(spec, dataset, [(drive, 1)])
    assert set(poses_of(drive)) == set(exact_trajectory(drive))
    other = open_drive(synthetic_drive(frames=4, seed=5, width=192, height=64, lead_vehicles=1, drive_id=2))
    assert other.name != drive.name
    with pytest.raises(DataError, match="poses build"):
        validation_poses(spec, dataset, [(drive, 1), (other, 1)])
    plain = ModelSpec("monodepth2l", 18, 0.1, 100.0, 64, 192, 4, prior="ground", prior_bound=0.5)
    assert validation_poses(plain, dataset, [(other, 1)]) is None
