"""Depth of one image (and its sparse LiDAR) with a trained checkpoint, at the image's own size.

The network's inputs are made at its training resolution (:mod:`learn.deploy.inputs`), the
disparity of scale 0 is upsampled to the input size (bilinear, as in Monodepth2's evaluation) and
turned into metres. The network is a PyTorch checkpoint's or an exported ONNX file's (``lidartouch
export``, run by ONNX Runtime), each behind its backend (:mod:`learn.deploy.backends`); the rest of
the path is the same for both.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from geoservice.errors import DataError
from geoservice.kitti.drive import Drive
from geoservice.types import SparseDepth
from learn.checkpoint import Checkpoint, ModelSpec, load_checkpoint
from learn.deploy import int8_cpu
from learn.deploy.backends import OnnxBackend, TorchBackend
from learn.deploy.inputs import Inputs, blank_inputs, drive_inputs, drive_lidar, image_inputs, one_frame_refusal
from learn.deploy.lanes import lane_pool
from learn.deploy.onnx_network import OnnxNetwork, is_onnx_path
from learn.networks.base import DepthNet, disp_to_depth
from learn.networks.depth_net import DISPLAY_NAMES
from learn.networks.no_init import build_with_weights

if TYPE_CHECKING:   # annotations only: inference does not import the training config (pydantic)
    from learn.config import Precision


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
        # Frames of a batch run at once, each on its own thread (in_lanes); 1: one forward of them all.
        self.lanes = 1
        self._lanes: ThreadPoolExecutor | None = None
        self.runtime = (OnnxBackend(model, precision, compile) if isinstance(model, OnnxNetwork)
                        else TorchBackend(model, device, precision, compile))
        # What the benches and int8 calibration reach for: the network, where it runs, its autocast dtype.
        self.model, self.network = self.runtime.model, self.runtime.network
        self.device, self.dtype = self.runtime.device, self.runtime.dtype

    @property
    def backend(self) -> str:
        """What runs the network: "pytorch" or "onnxruntime"."""
        return self.runtime.name

    @property
    def precision(self) -> str:
        """What the network computes in: "fp32", "bfloat16", "float16", or "int8" (a quantised ONNX file)."""
        return self.runtime.precision

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint, device: str = "cpu", source: str = "",
                        precision: Precision = "fp32", compile: bool = False) -> DepthPredictor:
        model = network_of(ckpt, device)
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
        if self.runtime.quantization is None:
            return None
        return int8_cpu.mismatch_warning(self.runtime.quantization, int8_cpu.this_cpu(),
                                         Path(self.source).name or "this model")

    def describe(self) -> str:
        """One line of what runs the network and why (printed at start-up by predict and evaluate,
        logged by the service), e.g. "Monodepth2-L 96x320 (step 1300) on PyTorch cpu, bfloat16 autocast +
        channels-last: this CPU computes bf16 natively"."""
        head = f"{DISPLAY_NAMES[self.spec.arch]} {self.spec.height}x{self.spec.width} (step {self.step})"
        return f"{head} on {self.runtime.describe()}"

    @property
    def info(self) -> dict:
        return {**self.spec.as_dict(), "step": self.step, "checkpoint": self.source, "backend": self.backend,
                "precision": self.precision}

    def drive_lidar(self, drive: Drive, frame: int, always: bool = False) -> SparseDepth | None:
        """:func:`learn.deploy.inputs.drive_lidar` for this model."""
        return drive_lidar(self.spec, drive, frame, always)

    def drive_inputs(self, drive: Drive, frame: int) -> list[torch.Tensor]:
        """:func:`learn.deploy.inputs.drive_inputs` for this model."""
        return drive_inputs(self.spec, drive, frame)

    def inputs(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None = None, K: np.ndarray | None = None
               ) -> Inputs:
        """The network's inputs for an image, its LiDAR and its camera's intrinsics
        (:func:`learn.deploy.inputs.image_inputs`)."""
        return image_inputs(self.spec, image, sparse, K)

    def warm_up(self) -> None:
        """One forward on a blank input of the training size in every lane (a compiled network compiles now)."""
        size = (self.spec.height, self.spec.width)
        self.predict_batch([blank_inputs(self.spec)] * self.lanes, [size] * self.lanes)

    def predict(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None = None,
                K: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 metres for an (H, W, 3) uint8 RGB image, its LiDAR and its camera's (3, 3)
        intrinsics (see :meth:`inputs`)."""
        return self.predict_inputs(self.inputs(image, sparse, K), image.shape[:2])

    def predict_inputs(self, inputs: tuple[torch.Tensor | None, ...], size: tuple[int, int]) -> np.ndarray:
        """(H, W) = ``size`` float32 metres from what :meth:`inputs` made of an image of that size (a
        caller may make the inputs of the next frame in another thread meanwhile)."""
        return self.predict_batch([inputs], [size])[0]

    def predict_batch(self, batch: list[tuple[torch.Tensor | None, ...]], sizes: list[tuple[int, int]]
                      ) -> list[np.ndarray]:
        """One (H, W) = ``sizes[i]`` float32 metres map per element of ``batch`` (each what :meth:`inputs` made
        of an image of that size): one forward of them all, or within :meth:`in_lanes` each frame on a lane of
        its own, at once; either keeps 2 CPU cores busier than a frame at a time (docs/benchmarks.md#predict)."""
        with self._lock, torch.inference_mode():
            if self._lanes is not None and len(batch) > 1:
                each = list(self._lanes.map(partial(frame_depth, self.runtime, self.spec), batch, sizes))
                self.last_network_s = max(seconds for _, seconds in each)
                return [depth for depth, _ in each]
            t0 = time.perf_counter()
            stacked = [torch.cat(ts) for ts in zip(*batch, strict=True) if ts[0] is not None]
            disp = self.runtime.disparity(stacked)
            self.last_network_s = time.perf_counter() - t0
            return [depth_map(disp[i:i + 1], size, self.spec) for i, size in enumerate(sizes)]

    @contextmanager
    def in_lanes(self, lanes: int) -> Iterator[int]:
        """Within it, :meth:`predict_batch` runs each frame of a batch on a thread of its own, at once,
        with torch's threads divided among them (:mod:`learn.deploy.lanes`: predict --drive 1.14-1.23x faster
        on 2 cores); yields the lanes used (1 where they do not fit: batches stay one forward)."""
        with lane_pool(self.backend, self.device, self.network is not self.model, lanes) as pool:
            self._lanes, self.lanes = pool, 1 if pool is None else lanes
            try:
                yield self.lanes
            finally:
                self._lanes, self.lanes = None, 1


def network_of(ckpt: Checkpoint, device: str | torch.device) -> DepthNet:
    """The checkpoint's network built with its weights, channels-last for a CPU whatever layout it was
    trained in: every network's forward is then 0.83-0.98x the contiguous one's time (AVX2 or AVX-512,
    docs/benchmarks.md#predict). A network given to DepthPredictor itself (a training run validating its
    own) keeps its layout."""
    model = build_with_weights(ckpt.spec.build, ckpt.model)
    return model.to(memory_format=torch.channels_last) if torch.device(device).type == "cpu" else model


def frame_depth(runtime: TorchBackend | OnnxBackend, spec: ModelSpec, inputs: tuple[torch.Tensor | None, ...],
                size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """One frame's (H, W) = ``size`` float32 metres from its inputs, and the seconds of its forward alone
    (in the calling thread, in inference mode: a mode is its thread's)."""
    with torch.inference_mode():
        t0 = time.perf_counter()
        disp = runtime.disparity([t for t in inputs if t is not None])
        seconds = time.perf_counter() - t0
        return depth_map(disp, size, spec), seconds


def depth_map(disp: torch.Tensor, size: tuple[int, int], spec: ModelSpec) -> np.ndarray:
    """(1, 1, h, w) disparity -> (H, W) = ``size`` float32 metres (upsampled bilinearly in disparity)."""
    d = F.interpolate(disp.float(), size=tuple(size), mode="bilinear", align_corners=False)
    depth = disp_to_depth(d, spec.min_depth, spec.max_depth) * spec.depth_scale
    return depth[0, 0].float().cpu().numpy()


def load_one_frame(checkpoint_path: str | Path, device: str = "cpu", precision: Precision = "fp32",
                   compile: bool = False) -> DepthPredictor:
    """:meth:`DepthPredictor.load` for what gives one frame at a time (predict, serve): ValueError, in one
    line, for a checkpoint whose input holds past frames' beams."""
    predictor = DepthPredictor.load(checkpoint_path, device, precision, compile)
    refusal = one_frame_refusal(predictor.spec)
    if refusal:
        raise ValueError(refusal)
    return predictor
