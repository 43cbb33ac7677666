"""The inputs of a training step: one typed :class:`Batch`, built by the dataset and :func:`collate`."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from learn.networks.graph import PointGraph, batch_graphs


@dataclass
class Batch:
    """B samples stacked along a first dimension (what :func:`collate` returns), or one sample without
    it (what :class:`learn.data.dataset.DepthDataset` returns). S = number of source frames, (H, W) =
    the network resolution.

    image            (B, 3, H, W) float32   target RGB in [0, 1], the one the losses compare with
    image_aug        (B, 3, H, W) float32   the target as the network sees it (colour-jittered in training)
    sources          (B, S, 3, H, W)        source images, not jittered
    sources_aug      (B, S, 3, H, W)        source images with the target's jitter
    sparse_depth     (B, 1, H, W) float32   N-beam LiDAR depth, metres (camera z), 0 = no return
    K                (B, 3, 3) float32      intrinsics at (H, W), flip included
    pose_valid       (B, S) bool            a usable pose of the pose source; the losses ignore the
                                            sources where it is False
    imu_translation  (B, S) float32         |translation| target -> source camera from OXTS, metres
    imu_valid        (B, S) bool            whether OXTS gave that translation (0 in the value if not)
    frame            (B,) int64             target frame index
    drive            (B,) int64             index into the dataset's ``drives``
    flipped          (B,) bool              whether the sample was mirrored
    T                (B, S, 4, 4) float32   target camera -> source camera, metres (identity where not
                                            ``pose_valid``); None without a pose source
    gt_train         (B, 1, H, W) float32   ground truth at the network resolution, metres, 0 = none
                                            (supervised training only), else None
    prior            (B, 1, H, W) float32   classical completion of ``sparse_depth``, metres (a network
                                            with a prior channel only), else None
    lidar_target     (B, 1, H, W) float32   the LiDAR supervision where it differs from the input (a ring
                                            held out of ``sparse_depth``), metres, 0 = none, else None
    gt_depth         (B, 1, Hf, Wf)         full-resolution ground truth, metres, 0 = none (evaluation
                                            only, else None); a list of (1, Hf, Wf) when the drives of a
                                            batch have different image sizes
    graphs           [PointGraph] per stride  the point graphs of ``sparse_depth`` and ``K`` for a network
                                            that reads them (ACMNet: :mod:`learn.data.point_graphs`), else None
    """

    image: Tensor
    image_aug: Tensor
    sources: Tensor
    sources_aug: Tensor
    sparse_depth: Tensor
    K: Tensor
    pose_valid: Tensor
    imu_translation: Tensor
    imu_valid: Tensor
    frame: Tensor
    drive: Tensor
    flipped: Tensor
    T: Tensor | None = None
    gt_train: Tensor | None = None
    prior: Tensor | None = None
    lidar_target: Tensor | None = None
    gt_depth: Tensor | list[Tensor] | None = None
    graphs: list[PointGraph] | None = None

    def to(self, device: torch.device | str) -> Batch:
        """The batch with every tensor on ``device``."""
        def move(v):
            if isinstance(v, list):
                return [t.to(device, non_blocking=True) for t in v]   # Tensors or PointGraphs
            return None if v is None else v.to(device, non_blocking=True)

        return replace(self, **{f.name: move(getattr(self, f.name)) for f in fields(self)})


def _stack(name: str, values: list) -> Tensor | list | None:
    present = [v is not None for v in values]
    if not any(present):
        return None
    if not all(present):
        raise ValueError(f"samples of one batch differ: some have {name}, some do not")
    if name == "graphs":
        return batch_graphs(values)
    return torch.stack(values) if all(v.shape == values[0].shape for v in values) else list(values)


def collate(samples: list[Batch]) -> Batch:
    """Stack samples into a batch; a field whose tensors differ in shape (full-resolution ``gt_depth``
    of drives with different image sizes) becomes a list; the samples' point graphs become the batch's."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    return Batch(**{f.name: _stack(f.name, [getattr(s, f.name) for s in samples]) for f in fields(Batch)})
