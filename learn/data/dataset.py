"""A torch Dataset of LiDARTouch training / evaluation samples over one or more drives.

Each sample (a :class:`learn.data.batch.Batch` without the batch dimension) is a target frame t
with its source frames t + o (o in ``source_offsets``), resized to the training resolution, the
N-beam sparse depth of t computed on the fly, the relative poses from a pose source (or none, for
a pose network), the OXTS translation magnitudes (IMU loss) and, in evaluation, the ground-truth
depth at full resolution.

A sample is made in three steps (:mod:`learn.data.sample_steps`: load, augment, batch).
Augmentation (training only) is drawn from (seed, epoch, index) alone, so a run is reproducible
whatever the number of DataLoader workers; call :meth:`DepthDataset.set_epoch` each epoch (with
``persistent_workers=False``, so workers see it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from torch.utils.data import Dataset

from geoservice.depth.accumulated_depth import AccumulateParams
from geoservice.depth.sparsify import SparsifyParams
from geoservice.errors import DataError
from geoservice.kitti.drive import Drive, open_drive
from geoservice.types import POSE_METHODS, PoseMethod
from learn.data.augment import NONE as NO_AUGMENTATION
from learn.data.augment import Augmentation, JitterParams, draw_augmentation
from learn.data.batch import Batch
from learn.data.drive_reads import DriveReads
from learn.data.ground_truth import GT_SOURCES
from learn.data.pose_source import PoseSource
from learn.data.resize import PRIOR_METHODS
from learn.data.sample_steps import augment_sample, load_sample, to_batch


@dataclass(frozen=True)
class DatasetConfig:
    """What a sample holds. ``height``/``width``: training resolution, px. ``pose_method``: which
    poses of the cache to read ("pnp", "filtered", "smoothed"). ``gt_source``: ground truth in
    evaluation ("auto", "improved", "velodyne"; None for none). ``cache_images``: keep the resized
    images in this process's memory; ``cache_dir``: keep them and the LiDAR returns on disk, for every
    worker and epoch (:class:`learn.data.frame_cache.FrameCache`). ``prior``: the classical completion
    (:data:`learn.data.resize.PRIOR_METHODS`) of the LiDAR input given with each sample (None: none);
    ``holdout_ring_prob``: in training, the chance that one ring of the input is held out of it (and
    of the prior) and only supervises, so a network learns how depth goes on between and beyond rings.
    ``accumulate``: in training, the LiDAR supervision is the frame's own returns with the filtered
    returns of its window's other frames (:mod:`geoservice.depth.accumulated_depth`, moved with the pose
    cache's smoothed trajectory), the input staying the frame's own. ``input_accumulate``: the causal
    variant, whose LiDAR input and prior hold the frame's returns with the filtered returns of the
    frames before it (a window P:0), in training and evaluation alike.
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
    accumulate: AccumulateParams | None = None
    input_accumulate: AccumulateParams | None = None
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
        if self.prior is not None and self.prior not in PRIOR_METHODS:
            raise ValueError(f"prior must be one of {PRIOR_METHODS} or None")
        if not 0.0 <= self.holdout_ring_prob <= 1.0:
            raise ValueError("holdout_ring_prob must lie in [0, 1]")
        if self.input_accumulate is not None and not self.input_accumulate.window.causal:
            raise ValueError("the accumulated input is causal: a window P:0")


def valid_targets(drive: Drive, offsets: Sequence[int]) -> list[int]:
    """Frames with an image and a scan whose every source frame has an image."""
    images = set(drive.image_frames)
    scans = set(drive.scan_frames)
    return [t for t in sorted(images & scans) if all(t + o in images for o in offsets)]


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

    def augmentation(self, index: int) -> Augmentation:
        """The flip, jitter and held-out ring of sample ``index`` in the current epoch (none in evaluation)."""
        if not self.train:
            return NO_AUGMENTATION
        cfg = self.config
        return draw_augmentation(cfg.seed, self.epoch, index, cfg.flip_prob, cfg.jitter, cfg.holdout_ring_prob)

    def __getitem__(self, index: int) -> Batch:
        di, t = self.samples[index]
        aug = self.augmentation(index)
        loaded = load_sample(self.reads, di, t, self.train)
        sample, images_aug = augment_sample(loaded, aug, self.reads, self.train)
        return to_batch(sample, images_aug, aug.flip, self.reads)
