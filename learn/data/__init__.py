"""Datasets of LiDARTouch samples: frames, sparse LiDAR depth, poses, augmentation."""

from learn.data.augment import Augmentation, JitterParams, apply_jitter, flip_intrinsics, mirror_pose
from learn.data.batch import Batch, collate
from learn.data.dataset import DatasetConfig, DepthDataset, valid_targets
from learn.data.resize import resize_image, resize_sparse_depth
from learn.data.splits import SplitSamples, samples_from_split

__all__ = [
    "Augmentation",
    "Batch",
    "DatasetConfig",
    "DepthDataset",
    "JitterParams",
    "SplitSamples",
    "apply_jitter",
    "collate",
    "flip_intrinsics",
    "mirror_pose",
    "resize_image",
    "resize_sparse_depth",
    "samples_from_split",
    "valid_targets",
]
