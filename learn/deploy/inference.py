"""Depth of one image (and its sparse LiDAR) with a trained checkpoint, at the image's own size.

The image is resized to the checkpoint's training resolution, the LiDAR returns are moved to the
resized image without inventing points (as the training data are: see
:func:`learn.data.resize.resize_sparse_depth`), the disparity of scale 0 is upsampled to the input
size (bilinear, as in Monodepth2's evaluation) and turned into metres. The network is a PyTorch
checkpoint's or an exported ONNX file's (``lidartouch export``, run by ONNX Runtime:
:mod:`learn.deploy.onnx_network`); the rest of the path is the same for both.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.geometry.projection import scale_intrinsics
from geoservice.kitti.drive import Drive
from geoservice.types import SparseDepth
from learn.checkpoint import Checkpoint, ModelSpec, load_checkpoint
from learn.config import Precision
from learn.data.resize import prior_map, resize_image, resize_sparse_depth, sparse_map_to_points
from learn.deploy import int8_cpu
from learn.deploy.onnx_network import OnnxNetwork, is_onnx_path
from learn.networks.base import DepthNet, cast_weights_for_autocast, disp_to_depth
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.depth_net import DISPLAY_NAMES
from learn.precision import autocast, autocast_dtype, precision_name


def use_available_cpus() -> int:
    """Set torch's threads to the CPUs this process may run on (its affinity: a container's cpuset,
    taskset), not the machine's count, which oversubscribes a confined process; returns the count."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


class DepthPredictor:
    """A loaded checkpoint. ``predict`` is serialised by a lock, so one instance may be shared by threads."""

    def __init__(self, model: DepthNet | OnnxNetwork, spec: ModelSpec, device: str | torch.device = "cpu",
                 step: int = 0, source: str = "", precision: Precision = "fp32", compile: bool = False) -> None:
        """Predict with ``model`` (built from ``spec``) on ``device``, in eval mode (a training run
        validates its own network this way, in fp32; call ``model.train()`` afterwards). An
        :class:`OnnxNetwork` computes in fp32 on its own providers: precision "auto" or "fp32" only,
        no ``compile``; ValueError otherwise.

        ``precision``: "fp32", or "auto" / "bf16" / "fp16": channels-last and autocast to that dtype
        where the device computes it (the fast path of ``predict``, ``evaluate`` and the service; the
        network and its decoder converted in place). ``compile``: run the network through
        ``torch.compile`` (faster forwards after a first call of most of a minute: docs/benchmarks.md;
        worth it for long evaluations and servers)."""
        self.spec = spec
        self.step = step
        self.source = source
        # The seconds of the last predict's network forward alone (its inputs made, its output not yet
        # resized), for the frame rates of lidartouch predict.
        self.last_network_s = 0.0
        self._lock = threading.Lock()
        if isinstance(model, OnnxNetwork):
            if precision not in ("auto", "fp32") or compile:
                raise ValueError("an ONNX model computes in fp32 as exported: use --precision auto or fp32, "
                                 "without --compile")
            self.device, self.dtype = torch.device("cpu"), None  # its inputs and outputs are CPU tensors
            self.model = self.network = model
            return
        self.device = torch.device(device)
        self._asked = precision
        self.dtype = autocast_dtype(precision, self.device)
        self.model = model.to(self.device).eval()
        if self.dtype is not None:
            self.model = self.model.to(memory_format=torch.channels_last)
            for m in self.model.modules():
                if isinstance(m, DepthDecoder):
                    m.fp32_under_autocast = False
            cast_weights_for_autocast(self.model, self.dtype)
        self.network = torch.compile(self.model) if compile else self.model

    @property
    def backend(self) -> str:
        """What runs the network: "pytorch" or "onnxruntime"."""
        return "onnxruntime" if isinstance(self.model, OnnxNetwork) else "pytorch"

    @property
    def precision(self) -> str:
        """What the network computes in: "fp32", "bfloat16", "float16", or "int8" (a quantised ONNX file)."""
        if isinstance(self.model, OnnxNetwork):
            return self.model.precision
        return precision_name(self.dtype)

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint, device: str = "cpu", source: str = "",
                        precision: Precision = "fp32", compile: bool = False) -> DepthPredictor:
        model = ckpt.spec.build()
        model.load_state_dict(ckpt.model)
        return cls(model, ckpt.spec, device, 0 if ckpt.state is None else ckpt.state.step, source, precision, compile)

    @classmethod
    def load(cls, checkpoint_path: str | Path, device: str = "cpu", precision: Precision = "fp32",
             compile: bool = False) -> DepthPredictor:
        """A checkpoint, or an exported ``.onnx`` file (:mod:`learn.deploy.onnx_network`); DataError naming
        the file when it is neither."""
        if is_onnx_path(checkpoint_path):
            threads = use_available_cpus()
            try:
                network = OnnxNetwork.load(checkpoint_path, device, threads)
                return cls(network, network.spec, device, network.step, str(checkpoint_path), precision, compile)
            except ValueError as exc:
                raise DataError(checkpoint_path, str(exc)) from None
        ckpt = load_checkpoint(checkpoint_path, map_location="cpu")
        if torch.device(device).type == "cpu":
            use_available_cpus()
        try:
            return cls.from_checkpoint(ckpt, device, str(checkpoint_path), precision, compile)
        except (KeyError, RuntimeError, ValueError) as exc:
            raise DataError(checkpoint_path, f"checkpoint does not match its network ({exc.__class__.__name__})"
                            ) from None

    @property
    def needs_lidar(self) -> bool:
        return self.spec.needs_lidar

    @property
    def warning(self) -> str | None:
        """One line where this model may compute wrong depth on this CPU (an int8 file made for CPUs
        with VNNI on an x86 CPU without: :func:`learn.deploy.int8_cpu.mismatch_warning`), else None."""
        if not isinstance(self.model, OnnxNetwork) or self.model.quantization is None:
            return None
        return int8_cpu.mismatch_warning(self.model.quantization, int8_cpu.this_cpu(),
                                         Path(self.source).name or "this model")

    def describe(self) -> str:
        """One line of what runs the network and why (printed at start-up by predict and evaluate,
        logged by the service), e.g. "Monodepth2-L 96x320 (step 1300) on PyTorch cpu, bfloat16 autocast +
        channels-last: this CPU computes bf16 natively"."""
        head = f"{DISPLAY_NAMES[self.spec.arch]} {self.spec.height}x{self.spec.width} (step {self.step})"
        if isinstance(self.model, OnnxNetwork):
            return f"{head} on ONNX Runtime, {self.precision} (as exported)"
        if self.dtype is None:
            why = ("no native bf16 on this CPU (an exported .onnx is the faster path here)"
                   if self.device.type == "cpu" and self._asked == "auto" else f"--precision {self._asked}")
            return f"{head} on PyTorch {self.device}, fp32: {why}"
        why = "this CPU computes bf16 natively" if self._asked == "auto" else f"--precision {self._asked}"
        return f"{head} on PyTorch {self.device}, {self.precision} autocast + channels-last: {why}"

    @property
    def info(self) -> dict:
        return {**self.spec.as_dict(), "step": self.step, "checkpoint": self.source, "backend": self.backend,
                "precision": self.precision}

    def drive_lidar(self, drive: Drive, frame: int, always: bool = False) -> SparseDepth | None:
        """The LiDAR of a frame of a drive as this model takes it: its ``spec.beams``-beam sparse depth
        (:func:`geoservice.depth.sparsify.frame_sparse_depth`), None for a camera-only model unless
        ``always`` (for a preview or a completion beside it)."""
        if not (self.needs_lidar or always):
            return None
        return frame_sparse_depth(drive, frame, SparsifyParams(beams=self.spec.beams))[0]

    def drive_inputs(self, drive: Drive, frame: int) -> list[torch.Tensor]:
        """The tensors the network is given for a frame of a drive (those of :meth:`inputs` that are not
        None, in the network's order): for timing the network alone and calibrating int8."""
        image, sparse = drive.image(frame), self.drive_lidar(drive, frame)
        return [t for t in self.inputs(image, sparse, drive.calibration.K) if t is not None]

    def inputs(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None = None, K: np.ndarray | None = None
               ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The network's inputs for an (H, W, 3) uint8 RGB image: (1, 3, h, w) float in [0, 1],
        (1, 1, h, w) sparse depth in metres (None for a camera-only network; (1, 2, h, w) with its
        classical completion for a network with a prior) and (1, 3, 3) intrinsics (None unless the
        network reads them) at the training resolution, made as the training samples are
        (:class:`learn.data.dataset.DepthDataset`).

        ``K``: (3, 3) px, the camera's intrinsics at the image's own size; required by a network that
        back-projects its LiDAR (ACMNet), not used by the others.

        ``sparse``: the LiDAR of the image, required by LiDAR models: a :class:`SparseDepth` projected
        into it (its returns keep their sub-pixel positions, exactly as in training), or an (H, W) depth
        map in metres, 0 = no return (a KITTI depth PNG, whose returns sit at pixel centres).
        """
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        h0, w0 = image.shape[:2]
        size = (self.spec.width, self.spec.height)
        x = torch.from_numpy(resize_image(image, size)).permute(2, 0, 1)[None].float().div_(255.0)
        k = self._intrinsics(K, (w0, h0))
        if not self.needs_lidar:
            return x, None, k
        if sparse is None:
            raise ValueError(f"this {self.spec.arch} checkpoint needs the LiDAR (a scan or a sparse depth map)")
        if isinstance(sparse, np.ndarray):
            if sparse.shape != (h0, w0):
                raise ValueError(f"sparse depth is {sparse.shape[1]}x{sparse.shape[0]}, the image {w0}x{h0}")
            sparse = sparse_map_to_points(sparse)
        elif sparse.depth.shape != (h0, w0):
            raise ValueError(f"the LiDAR was projected into a {sparse.depth.shape[1]}x{sparse.depth.shape[0]} "
                             f"image, the image is {w0}x{h0}")
        lidar = torch.from_numpy(resize_sparse_depth(sparse, (w0, h0), size))[None, None].float()
        if not self.spec.needs_prior:
            return x, lidar, k
        if sparse.rings is None and self.spec.prior != "nearest":
            raise ValueError(f"this checkpoint completes its LiDAR by {self.spec.prior} interpolation, which needs "
                             "the ring of each return: give the scan, not a depth map")
        prior = prior_map(sparse.uv, sparse.z, sparse.rings, (w0, h0), size, self.spec.prior)
        return x, torch.cat([lidar, torch.from_numpy(prior)[None, None]], dim=1), k

    def _intrinsics(self, K: np.ndarray | None, size: tuple[int, int]) -> torch.Tensor | None:
        """(1, 3, 3) the (3, 3) ``K`` of an image of ``size`` (W, H) at the training size, for a network
        that reads it (else None); ValueError when it needs one and has none."""
        if not self.spec.needs_intrinsics:
            return None
        if K is None or np.shape(K) != (3, 3):
            raise ValueError(f"this {self.spec.arch} checkpoint back-projects its LiDAR: give the camera intrinsics "
                             "(the calibration, or fx, fy, cx, cy)")
        scaled = scale_intrinsics(np.asarray(K, np.float64), size, (self.spec.width, self.spec.height))
        return torch.from_numpy(scaled.astype(np.float32))[None]

    def warm_up(self) -> None:
        """One forward on a blank input of the training size (a compiled network compiles now)."""
        h, w = self.spec.height, self.spec.width
        no_returns = SparseDepth(depth=np.zeros((h, w), np.float32), uv=np.zeros((0, 2)), z=np.zeros(0, np.float32),
                                 index=np.zeros(0, np.int64), rings=np.zeros(0, np.int64))
        K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float64)   # any camera: no returns to place
        self.predict(np.zeros((h, w, 3), np.uint8), no_returns if self.needs_lidar else None, K)

    def predict(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None = None,
                K: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 metres for an (H, W, 3) uint8 RGB image, its LiDAR and its camera's (3, 3)
        intrinsics (see :meth:`inputs`)."""
        return self.predict_inputs(self.inputs(image, sparse, K), image.shape[:2])

    def predict_inputs(self, inputs: tuple[torch.Tensor | None, ...], size: tuple[int, int]) -> np.ndarray:
        """(H, W) = ``size`` float32 metres from what :meth:`inputs` made of an image of that size (a
        caller may make the inputs of the next frame in another thread meanwhile)."""
        with self._lock, torch.inference_mode():
            t0 = time.perf_counter()
            with autocast(self.device, self.dtype):
                disp = self.network(*(t.to(self.device) for t in inputs if t is not None))[0]
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.last_network_s = time.perf_counter() - t0
            disp = F.interpolate(disp.float(), size=tuple(size), mode="bilinear", align_corners=False)
            depth = disp_to_depth(disp, self.spec.min_depth, self.spec.max_depth) * self.spec.depth_scale
        return depth[0, 0].float().cpu().numpy()
