"""The three steps that make one training / evaluation sample: load, augment, batch.

:func:`load_sample` reads what a target frame has (images at the training resolution, intrinsics,
poses, IMU translations, LiDAR returns, ground truth); :func:`augment_sample` applies one drawn
:class:`learn.data.augment.Augmentation` (a ring held out of the LiDAR input, a horizontal flip of
every image, map, intrinsics and pose, a colour jitter) and makes the LiDAR maps; :func:`to_batch`
turns the result into a :class:`learn.data.batch.Batch` without its batch dimension. Each map of a
sample is an (H, W) float32 array in metres, 0 = none, so that one flip serves them all.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from geoservice.geometry.projection import scale_intrinsics
from learn.data.augment import Augmentation, apply_jitter, flip_intrinsics, holdout_mask, mirror_pose
from learn.data.batch import Batch
from learn.data.drive_reads import DriveReads
from learn.data.point_graphs import sample_graphs
from learn.data.resize import prior_map, resize_returns


@dataclass
class LoadedSample:
    """A target frame as read, before augmentation. (H, W): the training resolution; (W0, H0): the
    image's own size; S source frames; M LiDAR returns.

    images      (1 + S, 3, H, W) float32 in [0, 1]: the target, then the sources
    K           (3, 3) intrinsics at (H, W)
    T           (S, 4, 4) target camera -> source camera, metres; pose_ok (S,) bool
    imu         (S,) |translation| from OXTS, metres; imu_ok (S,) bool
    returns     (uv (M, 2) px at (W0, H0), z (M,) metres, rings (M,))
    native      (W0, H0)
    maps        name -> (H, W) map flipped with the images ("gt_train" in supervised training)
    gt_depth    (H0, W0) ground truth in evaluation, else None (never flipped: evaluation is not)
    """

    drive: int
    frame: int
    images: torch.Tensor
    K: np.ndarray
    T: np.ndarray
    pose_ok: np.ndarray
    imu: np.ndarray
    imu_ok: np.ndarray
    returns: tuple[np.ndarray, np.ndarray, np.ndarray]
    native: tuple[int, int]
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    gt_depth: np.ndarray | None = None


def _to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """(N, 3, H, W) float32 in [0, 1] from N (H, W, 3) uint8 images."""
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)


def _map_tensor(depth: np.ndarray) -> torch.Tensor:
    """(1, H, W) float32 tensor of an (H, W) map (a copy: flipped maps are views)."""
    return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None]


def load_sample(reads: DriveReads, di: int, t: int, train: bool) -> LoadedSample:
    """Step 1: what drive ``di`` has for target frame ``t`` under ``reads.config``. DataError on an
    image whose size disagrees with the calibration."""
    cfg = reads.config
    drive = reads.drives[di]
    size = (cfg.width, cfg.height)
    resized = [reads.resized_image(di, f) for f in [t] + [t + o for o in cfg.source_offsets]]
    h0, w0 = resized[0][1]
    drive.calibration.check_image_size((w0, h0), drive.image_path(t))
    T, pose_ok = reads.poses(di, t)
    imu, imu_ok = reads.imu_translations(di, t)
    loaded = LoadedSample(di, t, _to_tensor([im for im, _ in resized]),
                          scale_intrinsics(drive.calibration.K, (w0, h0), size), T, pose_ok, imu, imu_ok,
                          reads.returns(di, t), (w0, h0))
    if train and cfg.train_gt:
        gt = reads.ground_truth(drive, t, (h0, w0))
        loaded.maps["gt_train"] = cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST)  # no invented depths
    if not train and cfg.gt_source is not None:
        loaded.gt_depth = reads.ground_truth(drive, t, (h0, w0))
    return loaded


def lidar_maps(loaded: LoadedSample, aug: Augmentation, reads: DriveReads, train: bool) -> dict[str, np.ndarray]:
    """At the training resolution: "sparse_depth" (the LiDAR input, ``aug``'s ring held out of frame
    t's own returns; with ``config.input_accumulate``, beside the past frames' returns),
    "lidar_target" in a run that holds rings out or accumulates other frames' returns (the LiDAR
    supervision; otherwise the input supervises) and "prior" when the config asks for the classical
    completion of the input."""
    cfg = reads.config
    new_size = (cfg.width, cfg.height)
    uv, z, rings = loaded.returns
    depth = resize_returns(uv, z, loaded.native, new_size)
    maps = {"sparse_depth": depth}
    # Every sample of a run that holds rings out has a supervision map, so that batches stack.
    if train and cfg.accumulate is not None:
        acc_uv, acc_z = reads.accumulated(loaded.drive, loaded.frame, wanted=("uv", "z"))
        maps["lidar_target"] = resize_returns(acc_uv, acc_z, loaded.native, new_size)
    elif train and cfg.holdout_ring_prob > 0:
        maps["lidar_target"] = depth
    source = own = None
    if cfg.input_accumulate is not None:
        uv, z, rings, source = reads.accumulated(loaded.drive, loaded.frame, cfg.input_accumulate)
        own = source == loaded.frame
    keep = None if aug.holdout is None else holdout_mask(rings, aug.holdout) | (False if own is None else ~own)
    if keep is not None:
        uv, z, rings = uv[keep], z[keep], rings[keep]
        source, own = (None, None) if own is None else (source[keep], own[keep])
    if keep is not None or own is not None:
        maps["sparse_depth"] = resize_returns(uv, z, loaded.native, new_size)
    if cfg.prior is not None:
        maps["prior"] = prior_map(uv, z, rings, loaded.native, new_size, cfg.prior, source, own, loaded.K)
    return maps


def augment_sample(loaded: LoadedSample, aug: Augmentation, reads: DriveReads, train: bool
                   ) -> tuple[LoadedSample, torch.Tensor]:
    """Step 2: ``loaded`` with its LiDAR maps made and ``aug`` applied (flipped in place), and the
    images as the network sees them (jittered; the same tensor when ``aug`` has no jitter)."""
    loaded.maps.update(lidar_maps(loaded, aug, reads, train))
    if aug.flip:
        loaded.images = loaded.images.flip(-1)
        loaded.maps = {name: m[:, ::-1] for name, m in loaded.maps.items()}
        loaded.K = flip_intrinsics(loaded.K, reads.config.width)
        loaded.T = mirror_pose(loaded.T)
    images_aug = loaded.images if aug.jitter is None else apply_jitter(loaded.images, aug.jitter)
    return loaded, images_aug


def to_batch(sample: LoadedSample, images_aug: torch.Tensor, flipped: bool, reads: DriveReads) -> Batch:
    """Step 3: the :class:`Batch` of one augmented sample (no batch dimension)."""
    cfg = reads.config
    maps = sample.maps
    batch = Batch(
        image=sample.images[0], image_aug=images_aug[0], sources=sample.images[1:], sources_aug=images_aug[1:],
        sparse_depth=_map_tensor(maps["sparse_depth"]),
        K=torch.from_numpy(sample.K.astype(np.float32)), pose_valid=torch.from_numpy(sample.pose_ok),
        imu_translation=torch.from_numpy(sample.imu.astype(np.float32)), imu_valid=torch.from_numpy(sample.imu_ok),
        frame=torch.tensor(sample.frame, dtype=torch.int64), drive=torch.tensor(sample.drive, dtype=torch.int64),
        flipped=torch.tensor(flipped))
    for name in ("prior", "lidar_target", "gt_train"):
        if name in maps:
            setattr(batch, name, _map_tensor(maps[name]))
    if cfg.graph_strides:
        batch.graphs = sample_graphs(np.ascontiguousarray(maps["sparse_depth"]), sample.K, cfg.graph_strides,
                                     cfg.graph_k)
    if reads.has_poses:
        batch.T = torch.from_numpy(sample.T.astype(np.float32))
    if sample.gt_depth is not None:
        batch.gt_depth = torch.from_numpy(sample.gt_depth)[None]
    return batch
