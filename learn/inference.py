"""Depth of one image (and its sparse LiDAR) with a trained checkpoint, at the image's own size.

The image is resized to the checkpoint's training resolution with K scaled, the sparse depth is
moved to the resized image without inventing points, the disparity of scale 0 is upsampled to
the input size (bilinear, as in Monodepth2's evaluation) and turned into metres.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from geoservice.errors import DataError
from learn.checkpoint import build_from_spec, load_checkpoint
from learn.data.resize import resize_image, resize_sparse_depth, scale_intrinsics, sparse_map_to_points
from learn.networks.depth_net import disp_to_depth


def _default_K(width: int, height: int) -> np.ndarray:
    """KITTI-like intrinsics for an image of unknown calibration (only used to move the LiDAR
    returns to the resized image, where any consistent K gives the same pixels)."""
    f = 0.58 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


class DepthPredictor:
    """A loaded checkpoint. ``predict`` is serialised by a lock, so one instance may be shared by threads."""

    def __init__(self, payload: dict, device: str = "cpu", source: str = "") -> None:
        self.spec = dict(payload["spec"])
        self.device = torch.device(device)
        self.model = build_from_spec(self.spec)
        self.model.load_state_dict(payload["model"])
        self.model.to(self.device).eval()
        self.step = int(payload.get("state", {}).get("step", 0))
        self.source = source
        self._lock = threading.Lock()

    @classmethod
    def load(cls, checkpoint_path: str | Path, device: str = "cpu") -> DepthPredictor:
        payload = load_checkpoint(checkpoint_path, map_location="cpu")
        try:
            return cls(payload, device, str(checkpoint_path))
        except (KeyError, RuntimeError, ValueError) as exc:
            raise DataError(checkpoint_path, f"checkpoint does not match its network ({exc.__class__.__name__})"
                            ) from None

    @property
    def needs_lidar(self) -> bool:
        return bool(self.spec["needs_lidar"])

    @property
    def info(self) -> dict:
        keys = ("arch", "num_layers", "height", "width", "min_depth", "max_depth", "beams", "needs_lidar",
                "depth_scale")
        return {**{k: self.spec[k] for k in keys}, "step": self.step, "checkpoint": self.source}

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray | None = None,
                K: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 metres for an (H, W, 3) uint8 RGB image; ``sparse_depth`` (H, W) metres at
        the image's size (0 = no return), required by LiDAR models; ``K`` (3, 3) its intrinsics."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        h0, w0 = image.shape[:2]
        if self.needs_lidar and sparse_depth is None:
            raise ValueError(f"this {self.spec['arch']} checkpoint needs the LiDAR (a scan or a sparse depth map)")
        if sparse_depth is not None and sparse_depth.shape != (h0, w0):
            raise ValueError(f"sparse depth is {sparse_depth.shape[1]}x{sparse_depth.shape[0]}, the image {w0}x{h0}")
        size = (self.spec["width"], self.spec["height"])
        x = torch.from_numpy(resize_image(image, size)).permute(2, 0, 1)[None].float().div_(255.0)
        lidar = None
        if self.needs_lidar:
            K0 = _default_K(w0, h0) if K is None else np.asarray(K, np.float64)
            new_K = scale_intrinsics(K0, (w0, h0), size)
            small = resize_sparse_depth(sparse_map_to_points(sparse_depth), K0, new_K, size)
            lidar = torch.from_numpy(small)[None, None].float()
        with self._lock, torch.inference_mode():
            disp = self.model(x.to(self.device), None if lidar is None else lidar.to(self.device))[0]
            disp = F.interpolate(disp, size=(h0, w0), mode="bilinear", align_corners=False)
            depth = disp_to_depth(disp, self.spec["min_depth"], self.spec["max_depth"]) * self.spec["depth_scale"]
        return depth[0, 0].float().cpu().numpy()
