"""The pieces of one training step: what the network is fed beside the image, the overfitting
signs logged with the loss, what a step reports, and the batch norms' statistics made anew before a
checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from learn.checkpoint import ModelSpec
from learn.data.batch import Batch, collate
from learn.data.dataset import DepthDataset
from learn.deploy.inputs import lidar_channels
from learn.training.objective import PoseInputs


def network_lidar(batch: Batch, spec: ModelSpec) -> torch.Tensor | None:
    """What the network of ``spec`` is fed beside the image of ``batch``
    (:func:`learn.deploy.inputs.lidar_channels`: as predict feeds it)."""
    return lidar_channels(spec, batch.sparse_depth, batch.prior)


def run_network(model: torch.nn.Module, image: torch.Tensor, batch: Batch, spec: ModelSpec) -> list[torch.Tensor]:
    """The disparities of ``model`` (the network of ``spec``, or its DDP wrapper) for ``image`` and what
    ``batch`` gives it beside: the LiDAR (:func:`network_lidar`), K, and the point graphs where the
    data pipeline built them."""
    lidar = network_lidar(batch, spec)
    if batch.graphs is not None:
        return model(image, lidar, batch.K, graphs=batch.graphs)
    return model(image, lidar, batch.K)


def warp_poses(batch: Batch, pose_net: nn.Module | None, translation_scale: float) -> PoseInputs:
    """The poses the losses warp with: the pose source's (translations times ``translation_scale``, the
    PnP scale trick), or the pose network's predictions (their translations, which the IMU loss
    supervises, too)."""
    if pose_net is None:
        if batch.T is None:
            return PoseInputs(None, batch.pose_valid)
        T = batch.T.clone()
        T[..., :3, 3] *= translation_scale
        return PoseInputs(T, batch.pose_valid)
    T = torch.stack([pose_net(batch.image_aug, batch.sources_aug[:, j]) for j in range(batch.sources_aug.shape[1])],
                    dim=1)
    return PoseInputs(T, torch.ones(T.shape[:2], dtype=torch.bool, device=T.device), T[..., :3, 3])


BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)


def diagnostics(disp0: torch.Tensor, sparse: torch.Tensor, T: torch.Tensor | None,
                valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """The overfitting signs of the paper's appendix: median disparity with and without LiDAR, |t|
    (NaN where there is none: the masks' sizes are not read back to decide)."""
    has = sparse > 0
    d = disp0.detach()
    out = {"diag/median_disp_lidar": d.masked_fill(~has, float("nan")).nanmedian(),
           "diag/median_disp_no_lidar": d.masked_fill(has, float("nan")).nanmedian()}
    if T is not None:
        t = T.detach()[..., :3, 3].norm(dim=-1)
        out["diag/pose_translation_m"] = (t * valid).sum() / valid.sum()
    return out


@dataclass
class StepResult:
    """What one optimisation step reports: the loss parts and diagnostics (0-dim tensors, on the device
    until :func:`learn.training.objective.read_values` reads them) and the learning rate, and the
    full-resolution depth of the batch's scale 0 (B, 1, H, W), metres."""

    values: dict[str, torch.Tensor | float]
    depth: torch.Tensor | None


def recalibrate_batchnorm(model: nn.Module, dataset: DepthDataset, batches: int, batch_size: int, spec: ModelSpec,
                          device: torch.device) -> None:
    """Population statistics for the batch norms of ``model``, from its first ``batches`` batches of
    ``dataset``, before a checkpoint.

    The running averages lag far behind weights that change quickly (short runs, high learning
    rates): on the real drive after 100 steps, eval-mode depth was 55 % off at the LiDAR pixels
    against 10 % in train mode. Training itself never reads these statistics.
    """
    norms = [m for m in model.modules() if isinstance(m, BATCH_NORMS)]
    if batches == 0 or not norms:
        return
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
    was_training = model.training
    model.train()
    with torch.no_grad():
        for k in range(min(batches, len(dataset) // batch_size)):
            batch = collate([dataset[i] for i in range(k * batch_size, (k + 1) * batch_size)]).to(device)
            run_network(model, batch.image, batch, spec)
    for m, mom in zip(norms, saved, strict=True):
        m.momentum = mom
    model.train(was_training)
