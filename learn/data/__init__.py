"""Datasets of LiDARTouch samples: frames, sparse LiDAR depth, poses, augmentation.

The names below are imported on first use (PEP 562), not with the package: inference reads
``learn.data.resize`` alone, and importing the dataset with it (SciPy's k-d tree, GTSAM through the
pose build) cost ``lidartouch predict`` a third of a second of start-up for nothing."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "Augmentation": "augment", "JitterParams": "augment", "apply_jitter": "augment", "flip_intrinsics": "augment",
    "mirror_pose": "augment", "Batch": "batch", "collate": "batch", "DatasetConfig": "dataset",
    "DepthDataset": "dataset", "valid_targets": "dataset", "resize_image": "resize",
    "resize_sparse_depth": "resize", "SplitSamples": "splits", "samples_from_split": "splits",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
