"""An exported depth network (``lidartouch export``) run by ONNX Runtime, with the PyTorch networks' call.

The ONNX file holds the network of one checkpoint in fp32: inputs ``image`` (B, 3, H, W) float32 in
[0, 1] and, for a LiDAR network, ``sparse_depth`` (B, 1, H, W) float32 metres (0 = no return) (2
channels with a prior) and, for a network that back-projects it, ``intrinsics`` (B, 3, 3) float32 px,
at the checkpoint's training size with any batch; output ``disparity`` (B, 1, H, W), the network's first
(prediction) disparity. The checkpoint's :class:`~learn.checkpoint.ModelSpec` and step are metadata
of the file, so the file alone is enough to predict with it (:class:`learn.deploy.inference.DepthPredictor`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geoservice.errors import DataError
from learn.checkpoint import ModelSpec

FORMAT = "lidartouch-onnx/1"
# Metadata keys of an exported file.
FORMAT_KEY = "lidartouch.format"
SPEC_KEY = "lidartouch.spec"
STEP_KEY = "lidartouch.step"
# An int8 file's calibration summary (learn.deploy.quantize), JSON.
QUANTIZATION_KEY = "lidartouch.quantization"
IMAGE_INPUT = "image"
SPARSE_INPUT = "sparse_depth"
INTRINSICS_INPUT = "intrinsics"
OUTPUT = "disparity"


def is_onnx_path(path: str | Path) -> bool:
    """Whether ``path`` names an exported network (by its suffix, .onnx) rather than a checkpoint."""
    return Path(path).suffix.lower() == ".onnx"


def providers_for(device: str) -> list:
    """ONNX Runtime execution providers for a torch-style device name: "cpu" -> the CPU provider;
    "cuda" / "cuda:N" -> the CUDA provider on GPU N (then the CPU one, for the operators it lacks).
    ValueError when this onnxruntime has no CUDA provider or the device is neither."""
    import onnxruntime as ort

    dev = torch.device(device)
    if dev.type == "cpu":
        return ["CPUExecutionProvider"]
    if dev.type == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise ValueError("this onnxruntime has no CUDA provider (install onnxruntime-gpu), use --device cpu")
        return [("CUDAExecutionProvider", {"device_id": dev.index or 0}), "CPUExecutionProvider"]
    raise ValueError(f"an ONNX model runs on cpu or cuda, not {device!r}")


def input_names(spec: ModelSpec) -> list[str]:
    """The inputs of the exported network of ``spec``, in order."""
    return [IMAGE_INPUT] + [SPARSE_INPUT] * spec.needs_lidar + [INTRINSICS_INPUT] * spec.needs_intrinsics


class OnnxNetwork:
    """``network(image, sparse_depth) -> [disparity]`` on CPU tensors, as a PyTorch depth network is
    called for inference (:mod:`learn.networks.base`), computed by an ONNX Runtime session."""

    def __init__(self, session, spec: ModelSpec, step: int, path: Path, quantization: dict | None = None) -> None:
        self.session = session
        self.spec = spec
        self.step = step
        # The calibration summary of an int8 file (learn.deploy.quantize.QuantizationReport), None for fp32.
        self.quantization = quantization
        self.inputs = [i.name for i in session.get_inputs()]
        expected = input_names(spec)
        if self.inputs != expected:
            raise DataError(path, f"an exported {spec.arch} must take {expected}, this one takes {self.inputs}")

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", threads: int | None = None) -> OnnxNetwork:
        """The exported network in ``path``; DataError naming the file when it is missing, not ONNX, or not
        exported by lidartouch. ``threads``: ONNX Runtime's intra-op threads (None: its own choice)."""
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise DataError(path, "ONNX model file not found")
        providers = providers_for(device)
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        # Spinning threads would hold the CPUs after a run, and torch resizes the next image on the same CPUs.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            session = ort.InferenceSession(str(path), options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own types for a damaged or foreign file
            raise DataError(path, f"not a readable ONNX model ({exc.__class__.__name__})") from None
        meta = session.get_modelmeta().custom_metadata_map
        if meta.get(FORMAT_KEY) != FORMAT or SPEC_KEY not in meta:
            raise DataError(path, f"not an ONNX model exported by lidartouch (no {FORMAT_KEY} = {FORMAT} metadata)")
        try:
            spec = ModelSpec.from_dict(json.loads(meta[SPEC_KEY]))
            step = int(meta.get(STEP_KEY, 0))
            quantization = json.loads(meta[QUANTIZATION_KEY]) if QUANTIZATION_KEY in meta else None
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(path, f"damaged {SPEC_KEY} metadata ({exc.__class__.__name__})") from None
        return cls(session, spec, step, path, quantization)

    @property
    def precision(self) -> str:
        """"int8" for a file quantised by learn.deploy.quantize, else "fp32"."""
        return "fp32" if self.quantization is None else "int8"

    def __call__(self, image: Tensor, sparse_depth: Tensor | None = None, K: Tensor | None = None) -> list[Tensor]:
        given = {IMAGE_INPUT: image, SPARSE_INPUT: sparse_depth, INTRINSICS_INPUT: K}
        feeds = {}
        for name in self.inputs:
            if given[name] is None:
                raise ValueError(f"this {self.spec.arch} model needs {name}")
            feeds[name] = np.ascontiguousarray(given[name].detach().cpu().numpy(), dtype=np.float32)
        (disparity,) = self.session.run([OUTPUT], feeds)
        return [torch.from_numpy(disparity)]
