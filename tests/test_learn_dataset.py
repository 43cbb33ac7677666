"""The training dataset: shapes, intrinsics and sparse depth under resizing and flipping, poses from
a pose cache, jitter shared by target and sources, reproducibility."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace

import cv2
import numpy as np
import pytest
import torch

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.geometry.projection import (
    backproject,
    pixel_indices,
    project,
    scale_intrinsics,
    sparse_depth_from_camera_points,
)
from geoservice.geometry.se3 import make_T, relative, rot_y, transform_points
from geoservice.kitti.drive import open_drive
from geoservice.poses.cache import PoseCache
from geoservice.types import PoseStatus, RelativePose
from learn.checkpoint import Checkpoint, ModelSpec
from learn.data import (
    Batch,
    DatasetConfig,
    DepthDataset,
    apply_jitter,
    collate,
    resize_image,
    samples_from_split,
)
from learn.data.augment import MIRROR, Jitter, hsv_to_rgb, rgb_to_hsv, shift_hue, shift_hue_torch
from learn.deploy.inference import DepthPredictor

SIZE = (160, 48)  # training (width, height): half of the synthetic drive
CFG = DatasetConfig(height=SIZE[1], width=SIZE[0])


@pytest.fixture(scope="module")
def drive(synthetic_drive):
    return open_drive(synthetic_drive(frames=4, seed=11, width=320, height=96, lead_vehicles=1))


@pytest.fixture(scope="module")
def pose_cache(drive, tmp_path_factory):
    """A cache with a known pose for (1, 0), a failed one for (1, 2), nothing for target 2."""
    path = tmp_path_factory.mktemp("cache") / "poses.sqlite"
    T = make_T(rot_y(0.05), [0.3, -0.1, -1.0])
    with PoseCache(path, params={"test": 1}) as cache:
        cache.register_drive(drive.name, str(drive.path), drive.layout, len(drive.frames))
        cache.add_poses(drive.name, [
            RelativePose(1, 0, T, PoseStatus.SMOOTHED, method="smoothed"),
            RelativePose(1, 2, None, PoseStatus.RANSAC_FAILED, method="smoothed"),
        ], requested={(1, 0), (1, 2)})
    return path, T


def check_sparse_resize(sd, K, K_new, new_size, resized: np.ndarray) -> None:
    """Every resized return is an original one at its scaled pixel; nearest wins; nothing invented."""
    w, h = new_size
    assert (resized > 0).sum() <= (sd.depth > 0).sum()
    assert np.isin(resized[resized > 0], sd.z).all()
    uv_new, _ = project(K_new, backproject(K, sd.uv, sd.z))
    cols, rows = pixel_indices(uv_new)
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    expected = np.zeros((h, w), np.float32)
    for c, r, z in sorted(zip(cols[inside], rows[inside], sd.z[inside], strict=True), key=lambda x: -x[2]):
        expected[r, c] = z  # written far to near: the nearest stays
    np.testing.assert_array_equal(resized, expected)
    # The scaled position is the pixel-centre map of the original coordinate.
    sx, sy = w / sd.depth.shape[1], h / sd.depth.shape[0]
    np.testing.assert_allclose(uv_new, (sd.uv + 0.5) * [sx, sy] - 0.5, atol=1e-9)


def test_shapes_and_eval_sample(drive):
    ds = DepthDataset([drive], CFG, train=False)
    assert ds.samples == [(0, 1), (0, 2)]
    s = ds[0]
    assert s.image.shape == (3, 48, 160) and s.image.dtype == torch.float32
    assert s.sources.shape == s.sources_aug.shape == (2, 3, 48, 160)
    assert s.sparse_depth.shape == (1, 48, 160)
    assert s.K.shape == (3, 3) and s.pose_valid.shape == (2,) and not s.pose_valid.any()
    assert s.T is None and s.gt_train is None and not s.flipped
    assert torch.equal(s.image, s.image_aug)  # no jitter in evaluation
    assert s.image.min() >= 0.0 and s.image.max() <= 1.0
    np.testing.assert_array_equal(s.gt_depth[0].numpy(), drive.depth_gt(1))
    expected = resize_image(drive.image(1), SIZE).astype(np.float32) / 255.0
    np.testing.assert_allclose(s.image.permute(1, 2, 0).numpy(), expected, atol=1e-6)
    assert int(s.frame) == 1 and int(s.drive) == 0
    assert DepthDataset([drive], CFG)[0].gt_depth is None
    b = collate([ds[0], ds[1]])
    assert b.image.shape == (2, 3, 48, 160) and b.frame.tolist() == [1, 2]


def test_intrinsics_follow_the_image_resize():
    """A blob drawn at a sub-pixel point moves where the scaled K projects that point."""
    K = np.array([[300.0, 0, 151.3], [0, 300.0, 47.8], [0, 0, 1]])
    X = np.array([[0.4, -0.1, 5.0]])
    u, v = project(K, X)[0][0]
    yy, xx = np.mgrid[0:96, 0:320]
    blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2)).astype(np.float32)
    for new in ((160, 48), (200, 70), (640, 192)):
        K2 = scale_intrinsics(K, (320, 96), new)
        u2, v2 = project(K2, X)[0][0]
        assert (u2, v2) == pytest.approx(((u + 0.5) * new[0] / 320 - 0.5, (v + 0.5) * new[1] / 96 - 0.5))
        small = resize_image(blob[..., None], new)
        small = small if small.ndim == 2 else small[..., 0]
        m = cv2.moments(small)
        assert (m["m10"] / m["m00"], m["m01"] / m["m00"]) == pytest.approx((u2, v2), abs=0.02)


@pytest.mark.parametrize("size", [SIZE, (200, 70)])
def test_sparse_depth_resize_invents_nothing(drive, size):
    ds = DepthDataset([drive], DatasetConfig(height=size[1], width=size[0]), train=False)
    s = ds[0]
    c = drive.calibration
    sd, _ = frame_sparse_depth(drive, 1, SparsifyParams(beams=4))
    K_new = scale_intrinsics(c.K, c.image_size, size)
    np.testing.assert_allclose(s.K.numpy(), K_new, rtol=1e-6)
    check_sparse_resize(sd, c.K, K_new, size, s.sparse_depth[0].numpy())


def test_flip_is_consistent(drive, pose_cache):
    path, T = pose_cache
    cfg = DatasetConfig(height=48, width=160, flip_prob=1.0, jitter=None)
    plain = DepthDataset([drive], cfg, pose_cache=path, train=False)[0]
    flipped = DepthDataset([drive], cfg, pose_cache=path)[0]
    assert bool(flipped.flipped)
    assert torch.equal(flipped.image, plain.image.flip(-1))
    assert torch.equal(flipped.sources, plain.sources.flip(-1))
    assert torch.equal(flipped.sparse_depth, plain.sparse_depth.flip(-1))
    K_f = flipped.K.double().numpy()
    assert K_f[0, 2] == pytest.approx(159 - plain.K[0, 2].item(), abs=1e-4)
    # The flipped depth map is the mirrored points projected with the flipped K.
    c = drive.calibration
    sd, _ = frame_sparse_depth(drive, 1, SparsifyParams(beams=4))
    X = backproject(c.K, sd.uv, sd.z) * [-1.0, 1.0, 1.0]
    K_new = scale_intrinsics(c.K, c.image_size, SIZE)
    K_new[0, 2] = 159 - K_new[0, 2]
    mirrored = sparse_depth_from_camera_points(X, K_new, SIZE).depth
    np.testing.assert_array_equal(flipped.sparse_depth[0].numpy(), mirrored)
    # The mirrored pose maps mirrored target points onto the mirrored source points.
    T_f = flipped.T[0].double().numpy()
    P = np.random.default_rng(0).uniform(-5, 5, (20, 3)) + np.array([0.0, 0.0, 10.0])
    np.testing.assert_allclose(transform_points(T_f, P @ MIRROR[:3, :3]),
                               transform_points(T, P) @ MIRROR[:3, :3], atol=1e-5)
    assert flipped.imu_translation.tolist() == plain.imu_translation.tolist()


def test_poses_from_cache(drive, pose_cache):
    path, T = pose_cache
    ds = DepthDataset([drive], CFG, pose_cache=path, train=False)
    s1, s2 = ds[0], ds[1]
    np.testing.assert_allclose(s1.T[0].numpy(), T, atol=1e-6)
    assert s1.pose_valid.tolist() == [True, False]  # (1, 2) failed
    assert torch.equal(s1.T[1], torch.eye(4))
    assert s2.pose_valid.tolist() == [False, False]  # not in the cache
    other = DepthDataset([drive], DatasetConfig(height=48, width=160, pose_method="pnp"), pose_cache=path,
                         train=False)
    assert not other[0].pose_valid.any()
    copy = pickle.loads(pickle.dumps(ds))  # what a DataLoader worker gets
    assert torch.equal(copy[0].T, s1.T)


def test_imu_translation_matches_the_trajectory(drive):
    s = DepthDataset([drive], CFG, train=False)[0]
    gt = drive.ground_truth_poses()
    expected = [np.linalg.norm(relative(gt[1], gt[f])[:3, 3]) for f in (0, 2)]
    assert s.imu_valid.all()
    np.testing.assert_allclose(s.imu_translation.numpy(), expected, rtol=1e-3)


def test_jitter_shared_by_target_and_sources(drive):
    ds = DepthDataset([drive], DatasetConfig(height=48, width=160, flip_prob=0.0))
    s = ds[0]
    aug = ds.augmentation(0)
    assert aug.jitter is not None and not aug.flip
    assert not torch.equal(s.image, s.image_aug)
    torch.testing.assert_close(apply_jitter(s.image, aug.jitter), s.image_aug)
    torch.testing.assert_close(apply_jitter(s.sources, aug.jitter), s.sources_aug)
    # The loss side stays un-jittered.
    plain = DepthDataset([drive], CFG, train=False)[0]
    assert torch.equal(s.image, plain.image) and torch.equal(s.sources, plain.sources)


def test_jitter_operations():
    x = torch.rand(2, 3, 8, 8, dtype=torch.float64)
    torch.testing.assert_close(hsv_to_rgb(rgb_to_hsv(x)), x)
    ident = Jitter(1.0, 1.0, 1.0, 0.0, (0, 1, 2, 3))
    torch.testing.assert_close(apply_jitter(x, ident), x)
    grey = torch.full((3, 4, 4), 0.5)
    out = apply_jitter(grey, Jitter(1.2, 0.8, 1.2, 0.05, (3, 2, 1, 0)))
    torch.testing.assert_close(out, torch.full((3, 4, 4), 0.6))  # grey is unchanged by hue and saturation


@pytest.mark.parametrize("turns", [0.03, -0.05, 0.5, -0.9])
def test_hue_shift_through_opencv_equals_the_closed_form(turns):
    x = torch.rand(2, 3, 3, 17, 23, generator=torch.Generator().manual_seed(1))
    x[0, 0, :, :4, :4] = 0.4  # grey pixels keep their colour
    fast = shift_hue(x, turns)  # float32 on the CPU: OpenCV's HSV
    exact = shift_hue(x.double(), turns)  # the torch closed form
    torch.testing.assert_close(shift_hue_torch(x, turns).double(), exact, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.double(), exact, atol=1e-5, rtol=0)
    assert fast.shape == x.shape and not torch.allclose(fast, x, atol=1e-2)
    torch.testing.assert_close(fast[0, 0, :, :4, :4], x[0, 0, :, :4, :4])


def test_jitter_closed_forms():
    x = torch.rand(2, 3, 3, 9, 11, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 0.5 + 0.25
    luma = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64).view(3, 1, 1)
    mean_grey = (x * luma).sum(-3, keepdim=True).mean(dim=(-3, -2, -1), keepdim=True)
    c = apply_jitter(x, Jitter(1.0, 1.3, 1.0, 0.0, (1,)))  # contrast alone, pivoting on each image's mean grey
    torch.testing.assert_close(c, ((x - mean_grey) * 1.3 + mean_grey).clamp(0, 1))
    s = apply_jitter(x, Jitter(1.0, 1.0, 0.7, 0.0, (2,)))  # saturation alone, towards each pixel's grey
    g = (x * luma).sum(-3, keepdim=True)
    torch.testing.assert_close(s, ((x - g) * 0.7 + g).clamp(0, 1))
    # float32 on the CPU (OpenCV's hue) and float64 (torch's) give the same jitter.
    j = Jitter(1.15, 0.85, 1.2, -0.04, (3, 1, 0, 2))
    torch.testing.assert_close(apply_jitter(x.float(), j).double(), apply_jitter(x, j), atol=1e-5, rtol=0)


def test_reproducible_with_a_seed(drive):
    def run(seed: int, epoch: int = 0) -> list[Batch]:
        ds = DepthDataset([drive], DatasetConfig(height=48, width=160, seed=seed))
        ds.set_epoch(epoch)
        return [ds[i] for i in range(len(ds))]

    a, b = run(3), run(3)
    for x, y in zip(a, b, strict=True):
        for f in fields(Batch):
            u, v = getattr(x, f.name), getattr(y, f.name)
            assert (u is None and v is None) or torch.equal(u, v), f.name
    ds = DepthDataset([drive], DatasetConfig(height=48, width=160, seed=3))
    draws = {(seed, epoch, i) for seed in range(3) for epoch in range(3) for i in range(2)}
    jitters = set()
    for seed, epoch, i in draws:
        ds.config = DatasetConfig(height=48, width=160, seed=seed)
        ds.set_epoch(epoch)
        jitters.add(ds.augmentation(i).jitter.brightness)
    assert len(jitters) == len(draws)


def test_collate_keeps_differently_sized_ground_truth_as_list(drive):
    a = DepthDataset([drive], CFG, train=False)[0]
    b = replace(DepthDataset([drive], CFG, train=False)[1], gt_depth=torch.zeros(1, 4, 6))
    out = collate([a, b])
    assert out.image.shape == (2, 3, 48, 160) and out.frame.tolist() == [1, 2]
    assert isinstance(out.gt_depth, list) and [g.shape for g in out.gt_depth] == [a.gt_depth.shape, (1, 4, 6)]
    assert out.T is None and out.gt_train is None
    with pytest.raises(ValueError, match="gt_depth"):
        collate([a, replace(b, gt_depth=None)])
    moved = out.to("cpu")
    assert torch.equal(moved.image, out.image) and isinstance(moved.gt_depth, list)


def test_real_drive_sample_and_split(data_root, real_drive):
    found = samples_from_split(data_root / "splits" / "eigen_test_files.txt", data_root / "kitti_raw", ())
    assert [d.name for d in found.drives] == [real_drive.name]
    assert found.missing_drives and found.samples
    assert all(0 <= f <= 50 for _, f in found.samples)
    with pytest.raises(DataError, match="source frame"):
        DepthDataset(found.drives, DatasetConfig(), samples=[(0, 0)], train=False)  # frame -1 is missing
    ds = DepthDataset(found.drives, DatasetConfig(source_offsets=()), samples=found.samples[:1], train=False)
    s = ds[0]
    assert s.image.shape == (3, 192, 640) and s.gt_depth.shape == (1, 375, 1242)
    c = real_drive.calibration
    t = found.samples[0][1]
    sd, _ = frame_sparse_depth(real_drive, t, SparsifyParams(beams=4))
    K_new = scale_intrinsics(c.K, c.image_size, (640, 192))
    np.testing.assert_allclose(s.K.numpy(), K_new, rtol=1e-6)
    check_sparse_resize(sd, c.K, K_new, (640, 192), s.sparse_depth[0].numpy())
    assert s.sources.shape == (0, 3, 192, 640) and s.imu_translation.shape == (0,)


def test_inference_feeds_the_network_what_training_fed_it(drive):
    """predict (and so evaluate, predict --scan and the service) moves a scan's returns to the network
    resolution from their sub-pixel positions, as the training samples do; a depth map (an uploaded
    KITTI PNG) only has pixel centres, which land elsewhere."""
    # 320x96 -> 192x64: not a whole ratio, where pixel centres and sub-pixel positions part
    spec = ModelSpec(arch="monodepth2l", num_layers=18, min_depth=0.1, max_depth=100.0, height=64, width=192, beams=4)
    predictor = DepthPredictor.from_checkpoint(Checkpoint(spec, {}, spec.build().state_dict()))
    sample = DepthDataset([drive], DatasetConfig(height=64, width=192), train=False)[0]
    sd, _ = frame_sparse_depth(drive, int(sample.frame), SparsifyParams(beams=4))
    image, lidar, no_K = predictor.inputs(drive.image(int(sample.frame)), sd)
    assert torch.equal(image[0], sample.image) and no_K is None
    assert torch.equal(lidar[0], sample.sparse_depth) and (lidar > 0).sum() > 100
    # A network that back-projects its LiDAR gets the sample's K at the network's size.
    acm = ModelSpec(arch="acmnet", num_layers=None, min_depth=0.1, max_depth=100.0, height=64, width=192, beams=4)
    acm_predictor = DepthPredictor.from_checkpoint(Checkpoint(acm, {}, acm.build().state_dict()))
    K = acm_predictor.inputs(drive.image(int(sample.frame)), sd, drive.calibration.K)[2]
    torch.testing.assert_close(K[0], sample.K)
    with pytest.raises(ValueError, match="intrinsics"):
        acm_predictor.inputs(drive.image(int(sample.frame)), sd)
    _, from_map, _ = predictor.inputs(drive.image(int(sample.frame)), sd.depth)
    assert not torch.equal(from_map[0], sample.sparse_depth)
    assert predictor.predict(drive.image(int(sample.frame)), sd).shape == (96, 320)


def test_frame_cache_gives_the_samples_made_without_it(drive, pose_cache, tmp_path):
    """Samples read back from the disk frame cache (by a DataLoader worker, then in this process) are
    the samples made from the PNGs and scans; a damaged entry is made again, not trusted."""
    from dataclasses import replace

    from torch.utils.data import DataLoader

    path, _ = pose_cache
    plain = DepthDataset([drive], CFG, pose_cache=path)
    cached = DepthDataset([drive], replace(CFG, cache_dir=str(tmp_path / "frames")), pose_cache=path)
    filled = list(DataLoader(cached, batch_size=None, num_workers=1))   # a worker fills the cache
    images = sorted((tmp_path / "frames").rglob("image_160x48/*.npy"))
    lidar = sorted((tmp_path / "frames").rglob("lidar_b4_rall_m0/*.npz"))
    assert [p.stem for p in images] == [f"{f:010d}" for f in range(4)] and len(lidar) == 2
    images[1].write_bytes(images[1].read_bytes()[:50])    # a truncated entry
    lidar[0].write_bytes(b"not a zip")
    for i in range(len(plain)):
        a, b = plain[i], cached[i]
        for x in (a, b, filled[i]):
            assert x.flipped == a.flipped
        for k in ("image", "image_aug", "sources", "sources_aug", "sparse_depth", "K", "T", "pose_valid"):
            assert torch.equal(getattr(a, k), getattr(b, k)), k
            assert torch.equal(getattr(a, k), getattr(filled[i], k)), k
    assert np.load(images[1]).shape == (48, 160, 3)       # remade
