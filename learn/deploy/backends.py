"""What runs a depth network for :class:`learn.deploy.inference.DepthPredictor`: PyTorch on a device
(fp32, or channels-last + autocast where the device computes a lower precision), or ONNX Runtime on
an exported file (fp32 or int8, as exported)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from learn.deploy.onnx_network import OnnxNetwork
from learn.networks.base import DepthNet, cast_weights_for_autocast
from learn.networks.depth_decoder import DepthDecoder
from learn.precision import autocast, autocast_dtype, precision_name

if TYPE_CHECKING:   # annotations only: inference does not import the training config (pydantic)
    from learn.config import Precision


class TorchBackend:
    """``model`` on ``device`` in eval mode. ``precision``: "fp32", or "auto" / "bf16" / "fp16":
    channels-last and autocast to that dtype where the device computes it (the network and its
    decoder converted in place). ``compile``: the forward through ``torch.compile``."""

    name = "pytorch"
    quantization = None

    def __init__(self, model: DepthNet, device: str | torch.device, precision: Precision, compile: bool) -> None:
        self.device = torch.device(device)
        self.asked = precision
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
    def precision(self) -> str:
        return precision_name(self.dtype)

    def disparity(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """The (B, 1, h, w) disparity of scale 0 for the network's (B, ...) inputs (any device)."""
        with autocast(self.device, self.dtype):
            disp = self.network(*(t.to(self.device) for t in inputs))[0]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return disp

    def describe(self) -> str:
        """How it computes and why, e.g. "PyTorch cpu, fp32: --precision fp32"."""
        if self.dtype is None:
            why = ("no native bf16 on this CPU (an exported .onnx is the faster path here)"
                   if self.device.type == "cpu" and self.asked == "auto" else f"--precision {self.asked}")
            return f"PyTorch {self.device}, fp32: {why}"
        why = "this CPU computes bf16 natively" if self.asked == "auto" else f"--precision {self.asked}"
        return f"PyTorch {self.device}, {self.precision} autocast + channels-last: {why}"


class OnnxBackend:
    """An exported network run by ONNX Runtime, which computes as exported: precision "auto" or "fp32"
    only, no ``compile``; ValueError otherwise. Its inputs and outputs are CPU tensors."""

    name = "onnxruntime"
    dtype = None

    def __init__(self, network: OnnxNetwork, precision: Precision, compile: bool) -> None:
        if precision not in ("auto", "fp32") or compile:
            raise ValueError("an ONNX model computes in fp32 as exported: use --precision auto or fp32, "
                             "without --compile")
        self.device = torch.device("cpu")
        self.model = self.network = network

    @property
    def precision(self) -> str:
        return self.network.precision

    @property
    def quantization(self) -> dict | None:
        return self.network.quantization

    def disparity(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        return self.network(*inputs)[0]

    def describe(self) -> str:
        return f"ONNX Runtime, {self.precision} (as exported)"
