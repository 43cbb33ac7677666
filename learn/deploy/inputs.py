"""What a depth network is given for one image, made in one place for predict, evaluation, the
service, export, int8 calibration and the benches; the LiDAR channels also for the training batches.

The image is resized to the network's training resolution, the LiDAR returns are moved to the
resized image without inventing points (as the training data are: see
:func:`learn.data.resize.resize_sparse_depth`), a prior network also gets the classical completion of
its LiDAR, and ACMNet the intrinsics at that size.
"""

from __future__ import annotations

import numpy as np
import torch

from geoservice.depth.accumulate import MovedReturns
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.geometry.projection import scale_intrinsics
from geoservice.kitti.drive import Drive
from geoservice.types import SparseDepth
from learn.checkpoint import ModelSpec
from learn.data.resize import prior_map, resize_image, resize_returns, resize_sparse_depth, sparse_map_to_points

Inputs = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]


def lidar_channels(spec: ModelSpec, sparse_depth: torch.Tensor, prior: torch.Tensor | None) -> torch.Tensor | None:
    """What the network of ``spec`` is fed beside the image: None (camera only), the (B, 1, H, W) sparse
    depth (metres, 0 = no return), or that and its classical completion, (B, 2, H, W)
    (:mod:`learn.networks.prior`)."""
    if not spec.needs_lidar:
        return None
    if not spec.needs_prior:
        return sparse_depth
    if prior is None:
        raise ValueError(f"this network takes the {spec.prior} completion of its LiDAR, and the batch has none")
    return torch.cat([sparse_depth, prior], dim=1)


def image_inputs(spec: ModelSpec, image: np.ndarray, sparse: SparseDepth | MovedReturns | np.ndarray | None = None,
                 K: np.ndarray | None = None) -> Inputs:
    """The network's inputs for an (H, W, 3) uint8 RGB image: (1, 3, h, w) float in [0, 1],
        (1, 1, h, w) sparse depth in metres (None for a camera-only network; (1, 2, h, w) with its
        classical completion for a network with a prior) and (1, 3, 3) intrinsics (None unless the
        network reads them) at the training resolution, made as the training samples are
        (:class:`learn.data.dataset.DepthDataset`).

        ``K``: (3, 3) px, the camera's intrinsics at the image's own size; required by a network that
        back-projects its LiDAR (ACMNet), not used by the others.

        ``sparse``: the LiDAR of the image, required by LiDAR models: a :class:`SparseDepth` projected
        into it (its returns keep their sub-pixel positions, exactly as in training), or an (H, W) depth
        map in metres, 0 = no return (a KITTI depth PNG, whose returns sit at pixel centres); for a
        network whose input holds past frames' beams (``spec.input_accumulate``), the
        :class:`MovedReturns` of its window (:mod:`learn.evaluation.accumulated_input`).
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    h0, w0 = image.shape[:2]
    size = (spec.width, spec.height)
    x = torch.from_numpy(resize_image(image, size)).permute(2, 0, 1)[None].float().div_(255.0)
    k = intrinsics_input(spec, K, (w0, h0))
    if not spec.needs_lidar:
        return x, None, k
    if sparse is None:
        raise ValueError(f"this {spec.arch} checkpoint needs the LiDAR (a scan or a sparse depth map)")
    if spec.input_accumulate or isinstance(sparse, MovedReturns):
        return (x, accumulated_lidar(spec, sparse, (w0, h0), K), k)
    if isinstance(sparse, np.ndarray):
        if sparse.shape != (h0, w0):
            raise ValueError(f"sparse depth is {sparse.shape[1]}x{sparse.shape[0]}, the image {w0}x{h0}")
        sparse = sparse_map_to_points(sparse)
    elif sparse.depth.shape != (h0, w0):
        raise ValueError(f"the LiDAR was projected into a {sparse.depth.shape[1]}x{sparse.depth.shape[0]} "
                         f"image, the image is {w0}x{h0}")
    lidar = torch.from_numpy(resize_sparse_depth(sparse, (w0, h0), size))[None, None].float()
    prior = None
    if spec.needs_prior:
        if sparse.rings is None and spec.prior != "nearest":
            raise ValueError(f"this checkpoint completes its LiDAR by {spec.prior} interpolation, which needs "
                             "the ring of each return: give the scan, not a depth map")
        prior = torch.from_numpy(prior_map(sparse.uv, sparse.z, sparse.rings, (w0, h0), size, spec.prior,
                                           K=prior_intrinsics(spec, K, (w0, h0))))[None, None]
    return x, lidar_channels(spec, lidar, prior), k


def one_frame_refusal(spec: ModelSpec) -> str | None:
    """Why a network of ``spec`` cannot be given one frame's LiDAR (None: it can): its input holds
    past frames' beams (``spec.input_accumulate``)."""
    if not spec.input_accumulate:
        return None
    return (f"this checkpoint takes its frame's beams with those of the {spec.input_accumulate} frames before it "
            "(data.input_accumulate): lidartouch evaluate feeds them; predict and serve give one frame")


def accumulated_lidar(spec: ModelSpec, moved: SparseDepth | MovedReturns | np.ndarray, size: tuple[int, int],
                      K: np.ndarray | None = None) -> torch.Tensor:
    """The LiDAR channels of a network whose input holds its frame's beams with those of the
    ``spec.input_accumulate`` frames before it, from their :class:`MovedReturns` in an image of ``size``
    (W, H). ValueError for anything else: one frame's LiDAR is not what such a network was trained on."""
    if not spec.input_accumulate:
        raise ValueError("this checkpoint takes one frame's LiDAR, not returns accumulated from other frames")
    if not isinstance(moved, MovedReturns):
        raise ValueError(one_frame_refusal(spec))
    new_size = (spec.width, spec.height)
    lidar = torch.from_numpy(resize_returns(moved.uv, moved.z, size, new_size))[None, None].float()
    prior = None
    if spec.needs_prior:
        prior = torch.from_numpy(prior_map(moved.uv, moved.z, moved.rings, size, new_size, spec.prior, moved.source,
                                           moved.own, prior_intrinsics(spec, K, size)))[None, None]
    return lidar_channels(spec, lidar, prior)


def training_intrinsics(spec: ModelSpec, K: np.ndarray | None, size: tuple[int, int], needs: str) -> np.ndarray:
    """(3, 3) float64: the (3, 3) ``K`` of an image of ``size`` (W, H) at the training size; ValueError
    saying what ``needs`` it (what the checkpoint does with it) when there is none."""
    if K is None or np.shape(K) != (3, 3):
        raise ValueError(f"this checkpoint {needs}: give the camera intrinsics (the calibration, or fx, fy, cx, cy)")
    return scale_intrinsics(np.asarray(K, np.float64), size, (spec.width, spec.height))


def prior_intrinsics(spec: ModelSpec, K: np.ndarray | None, size: tuple[int, int]) -> np.ndarray | None:
    """:func:`training_intrinsics` for a prior that needs them (``standing``; else None)."""
    if spec.prior != "standing":
        return None
    return training_intrinsics(spec, K, size, "stands the surfaces of its prior on the road")


def intrinsics_input(spec: ModelSpec, K: np.ndarray | None, size: tuple[int, int]) -> torch.Tensor | None:
    """(1, 3, 3) :func:`training_intrinsics` for a network that reads them (else None)."""
    if not spec.needs_intrinsics:
        return None
    scaled = training_intrinsics(spec, K, size, f"({spec.arch}) back-projects its LiDAR")
    return torch.from_numpy(scaled.astype(np.float32))[None]


def drive_lidar(spec: ModelSpec, drive: Drive, frame: int, always: bool = False) -> SparseDepth | None:
    """The LiDAR of a frame of a drive as the network of ``spec`` takes it: its ``spec.beams``-beam
    sparse depth (:func:`geoservice.depth.sparsify.frame_sparse_depth`), None for a camera-only network
    unless ``always`` (for a preview or a completion beside it)."""
    if not (spec.needs_lidar or always):
        return None
    return frame_sparse_depth(drive, frame, SparsifyParams(beams=spec.beams))[0]


def drive_inputs(spec: ModelSpec, drive: Drive, frame: int) -> list[torch.Tensor]:
    """The tensors the network is given for a frame of a drive (those of :func:`image_inputs` that are
    not None, in the network's order): for timing the network alone and calibrating int8."""
    image, sparse = drive.image(frame), drive_lidar(spec, drive, frame)
    return [t for t in image_inputs(spec, image, sparse, drive.calibration.K) if t is not None]


def blank_inputs(spec: ModelSpec) -> Inputs:
    """The network's inputs for a black frame of its training size with no returns (and any camera:
    there is nothing to place), for a forward that warms it up."""
    h, w = spec.height, spec.width
    no_returns = SparseDepth(depth=np.zeros((h, w), np.float32), uv=np.zeros((0, 2)), z=np.zeros(0, np.float32),
                             index=np.zeros(0, np.int64), rings=np.zeros(0, np.int64))
    K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float64)
    return image_inputs(spec, np.zeros((h, w, 3), np.uint8), no_returns if spec.needs_lidar else None, K)
