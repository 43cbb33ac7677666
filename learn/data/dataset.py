"""A torch Dataset of LiDARTouch training / evaluation samples over one or more drives.

Each sample (a :class:`learn.data.batch.Batch` without the batch dimension) is a target frame t
with its source frames t + o (o in ``source_offsets``), resized to the training resolution, the
N-beam sparse depth of t computed on the fly, the relative poses from a pose source (or none, for
a pose network), the OXTS translation magnitudes (IMU loss) and, in evaluation, the ground-truth
depth at full resolution.

Augmentation (training only) is drawn from (seed, epoch, index) alone, so a run is reproducible
whatever the number of DataLoader workers; call :meth:`DepthDataset.set_epoch` each epoch (with
``persistent_workers=False``, so workers see it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from geoservice.depth.completion import METHODS
from geoservice.depth.sparsify import SparsifyParams
from geoservice.errors import DataError
from geoservice.geometry.projection import scale_intrinsics
from geoservice.kitti.drive import Drive, open_drive
from geoservice.types import POSE_METHODS, PoseMethod
from learn.data.augment import (
    Jitter,
    JitterParams,
    apply_jitter,
    flip_intrinsics,
    mirror_pose,
    sample_jitter,
)
from learn.data.batch import Batch
from learn.data.drive_reads import DriveReads
from learn.data.ground_truth import GT_SOURCES
from learn.data.point_graphs import sample_graphs
from learn.data.pose_source import PoseSource
from learn.data.resize import prior_map, resize_returns


@dataclass(frozen=True)
class DatasetConfig:
    """What a sample holds. ``height``/``width``: training resolution, px. ``pose_method``: which
    poses of the cache to read ("pnp", "filtered", "smoothed"). ``gt_source``: ground truth in
    evaluation ("auto", "improved", "velodyne"; None for none). ``cache_images``: keep the resized
    images in this process's memory; ``cache_dir``: keep them and the LiDAR returns on disk, for every
    worker and epoch (:class:`learn.data.frame_cache.FrameCache`). ``prior``: the classical completion
    (:data:`geoservice.depth.completion.METHODS`) of the LiDAR input given with each sample (None: none);
    ``holdout_ring_prob``: in training, the chance that one ring of the input is held out of it (and
    of the prior) and only supervises, so a network learns how depth goes on between and beyond rings.
    ``graph_strides``, ``graph_k``: the point graphs (k nearest neighbours) of the LiDAR input at these
    strides with each sample, for a network that reads them (ACMNet; none when empty)."""

    height: int = 192
    width: int = 640
    source_offsets: tuple[int, ...] = (-1, 1)
    sparsify: SparsifyParams = field(default_factory=lambda: SparsifyParams(beams=4))
    pose_method: PoseMethod = "smoothed"
    flip_prob: float = 0.5
    jitter: JitterParams | None = field(default_factory=JitterParams)
    gt_source: str | None = "auto"
    seed: int = 0
    train_gt: bool = False
    cache_images: bool = False
    cache_dir: str | None = None
    prior: str | None = None
    holdout_ring_prob: float = 0.0
    graph_strides: tuple[int, ...] = ()
    graph_k: int = 6

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError("height and width must be positive")
        if 0 in self.source_offsets:
            raise ValueError("source offsets must be non-zero")
        if self.pose_method not in POSE_METHODS:
            raise ValueError(f"pose_method must be one of {POSE_METHODS}")
        if self.gt_source is not None and self.gt_source not in GT_SOURCES:
            raise ValueError(f"gt_source must be one of {GT_SOURCES} or None")
        if self.prior is not None and self.prior not in METHODS:
            raise ValueError(f"prior must be one of {METHODS} or None")
        if not 0.0 <= self.holdout_ring_prob <= 1.0:
            raise ValueError("holdout_ring_prob must lie in [0, 1]")


@dataclass(frozen=True)
class Augmentation:
    """The random choices of one sample. ``holdout``: None, or a number in [0, 1) that picks the ring
    held out of the LiDAR input among those that may be (:func:`holdout_mask`)."""

    flip: bool
    jitter: Jitter | None
    holdout: float | None = None


# A ring may be held out when it has at least this part of the points of the fullest ring in the image.
HOLDOUT_MIN_SHARE = 0.25


def holdout_mask(rings: np.ndarray, pick: float) -> np.ndarray | None:
    """(M,) bool: the returns kept in the input when one ring is held out, or None when fewer than
    three rings lie in the image (too few to interpolate between once one is gone). ``pick`` in [0, 1)
    chooses among the rings with at least :data:`HOLDOUT_MIN_SHARE` of the points of the fullest."""
    ids, counts = np.unique(rings, return_counts=True)
    if len(ids) < 3:
        return None
    eligible = ids[counts >= HOLDOUT_MIN_SHARE * counts.max()]
    return rings != eligible[min(int(pick * len(eligible)), len(eligible) - 1)]


def valid_targets(drive: Drive, offsets: Sequence[int]) -> list[int]:
    """Frames with an image and a scan whose every source frame has an image."""
    images = set(drive.image_frames)
    scans = set(drive.scan_frames)
    return [t for t in sorted(images & scans) if all(t + o in images for o in offsets)]


def _map_tensor(depth: np.ndarray) -> torch.Tensor:
    """(1, H, W) float32 tensor of an (H, W) map (a copy: flipped maps are views)."""
    return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None]


def _to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """(N, 3, H, W) float32 in [0, 1] from N (H, W, 3) uint8 images."""
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)


class DepthDataset(Dataset):
    """Samples (drive index, target frame) over ``drives`` (paths or opened drives).

    ``samples`` defaults to every valid target of every drive. ``pose_cache``: a pose cache file
    (opened read-only, once per process), a :class:`learn.data.pose_source.PoseSource`, or None.
    ``train``: augmentation on, no ground truth; otherwise no augmentation and "gt_depth" per
    ``config.gt_source``.
    """

    def __init__(self, drives: Sequence[str | Path | Drive], config: DatasetConfig | None = None,
                 samples: Sequence[tuple[int, int]] | None = None,
                 pose_cache: str | Path | PoseSource | None = None, train: bool = True) -> None:
        self.config = config or DatasetConfig()
        self.drives = [d if isinstance(d, Drive) else open_drive(d) for d in drives]
        self.train = train
        self.epoch = 0
        self.reads = DriveReads(self.drives, self.config, pose_cache)
        valid = [set(valid_targets(d, self.config.source_offsets)) for d in self.drives]
        if samples is None:
            samples = [(i, t) for i, ok in enumerate(valid) for t in sorted(ok)]
        self.samples = [(int(i), int(t)) for i, t in samples]
        # Checked here, not in a DataLoader worker halfway through an epoch.
        for i, t in self.samples:
            if not 0 <= i < len(self.drives):
                raise ValueError(f"sample refers to drive {i}, but there are {len(self.drives)} drives")
            if t not in valid[i]:
                raise DataError(self.drives[i].path, f"frame {t} lacks its image, scan or a source frame "
                                                     f"(offsets {self.config.source_offsets})")
        # Told of its pairs, a server's pose source fetches them in blocks.
        if self.reads.pose_source is not None:
            pairs: list[list[tuple[int, int]]] = [[] for _ in self.drives]
            for di, t in self.samples:
                pairs[di] += [(t, t + o) for o in self.config.source_offsets]
            for drive, wanted in zip(self.drives, pairs, strict=True):
                self.reads.pose_source.expect(drive.name, wanted)

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Draw other augmentations in this epoch."""
        self.epoch = int(epoch)

    # --- randomness ------------------------------------------------------------------------------
    def augmentation(self, index: int) -> Augmentation:
        """The flip and jitter of sample ``index`` in the current epoch (none in evaluation)."""
        if not self.train:
            return Augmentation(False, None)
        seed = np.random.SeedSequence([self.config.seed, self.epoch, int(index)]).generate_state(1, np.uint64)[0]
        g = torch.Generator().manual_seed(int(seed) & 0x7FFF_FFFF_FFFF_FFFF)
        flip = bool(torch.rand(1, generator=g).item() < self.config.flip_prob)
        jitter = None if self.config.jitter is None else sample_jitter(self.config.jitter, g)
        holdout = None
        if self.config.holdout_ring_prob > 0:
            held, pick = torch.rand(2, generator=g).tolist()
            holdout = pick if held < self.config.holdout_ring_prob else None
        return Augmentation(flip, jitter, holdout)

    # --- samples -----------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> Batch:
        di, t = self.samples[index]
        drive = self.drives[di]
        cfg = self.config
        size = (cfg.width, cfg.height)
        aug = self.augmentation(index)

        resized = [self.reads.resized_image(di, f) for f in [t] + [t + o for o in cfg.source_offsets]]
        h0, w0 = resized[0][1]
        calib = drive.calibration
        calib.check_image_size((w0, h0), drive.image_path(t))
        K = scale_intrinsics(calib.K, (w0, h0), size)
        images = _to_tensor([im for im, _ in resized])
        depth, target, prior = self._lidar(di, t, (w0, h0), aug)
        T, pose_ok = self.reads.poses(di, t)
        imu, imu_ok = self.reads.imu_translations(di, t)

        if aug.flip:
            images = images.flip(-1)
            depth, target, prior = (None if m is None else m[:, ::-1] for m in (depth, target, prior))
            K = flip_intrinsics(K, cfg.width)
            T = mirror_pose(T)
        images_aug = images if aug.jitter is None else apply_jitter(images, aug.jitter)

        sample = Batch(
            image=images[0], image_aug=images_aug[0], sources=images[1:], sources_aug=images_aug[1:],
            sparse_depth=_map_tensor(depth),
            K=torch.from_numpy(K.astype(np.float32)), pose_valid=torch.from_numpy(pose_ok),
            imu_translation=torch.from_numpy(imu.astype(np.float32)), imu_valid=torch.from_numpy(imu_ok),
            frame=torch.tensor(t, dtype=torch.int64), drive=torch.tensor(di, dtype=torch.int64),
            flipped=torch.tensor(aug.flip))
        if prior is not None:
            sample.prior = _map_tensor(prior)
        if target is not None:
            sample.lidar_target = _map_tensor(target)
        if cfg.graph_strides:
            sample.graphs = sample_graphs(np.ascontiguousarray(depth), K, cfg.graph_strides, cfg.graph_k)
        if self.reads.has_poses:
            sample.T = torch.from_numpy(T.astype(np.float32))
        if self.train and cfg.train_gt:
            gt = self.reads.ground_truth(drive, t, (h0, w0))
            gt = cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST)  # nearest: no invented depths
            sample.gt_train = torch.from_numpy(np.ascontiguousarray(gt[:, ::-1] if aug.flip else gt))[None]
        if not self.train and cfg.gt_source is not None:
            sample.gt_depth = torch.from_numpy(self.reads.ground_truth(drive, t, (h0, w0)))[None]
        return sample

    def _lidar(self, di: int, frame: int, size: tuple[int, int], aug: Augmentation
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """At the training resolution, (H, W) float32 metres, 0 = none: the LiDAR input, the LiDAR
        supervision in a run that holds rings out (else None: the input supervises), and the
        classical completion of the input when the config asks for one (else None)."""
        cfg = self.config
        new_size = (cfg.width, cfg.height)
        uv, z, rings = self.reads.returns(di, frame)
        depth = resize_returns(uv, z, size, new_size)
        # Every sample of a run that holds rings out has a supervision map, so that batches stack.
        target = depth if self.train and cfg.holdout_ring_prob > 0 else None
        keep = None if aug.holdout is None else holdout_mask(rings, aug.holdout)
        if keep is not None:
            uv, z, rings = uv[keep], z[keep], rings[keep]
            depth = resize_returns(uv, z, size, new_size)
        prior = None if cfg.prior is None else prior_map(uv, z, rings, size, new_size, cfg.prior)
        return depth, target, prior

