"""ONNX export of a depth checkpoint: the network in fp32, any batch, the checkpoint's spec as metadata.

The file is made by PyTorch's dynamo exporter (``torch.export`` then onnxscript), checked with
``onnx.checker`` (full check, shape inference included) and, before it is written, run by ONNX
Runtime beside the checkpoint on a batch of two example frames and on one: the export is refused
unless the depths agree to ``tolerance`` (relative, at the 99th percentile of the pixels, as
bench/inference.py compares every inference path with fp32). The largest difference is reported
beside it: float32 rounding in another order changes a disparity by ~1e-6, which at the far end of
the range (depth = 1 / (0.01 + 9.99 disp) m) is up to 1e-3 x depth / 1 m relative, a few 1e-3 at
100 m. What the file holds is described in :mod:`learn.deploy.onnx_network`, which runs it.
"""

from __future__ import annotations

import logging
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from geoservice import jsonio
from geoservice.fileio import atomic_write_bytes
from learn.checkpoint import Checkpoint, ModelSpec
from learn.deploy.onnx_network import (
    FORMAT,
    FORMAT_KEY,
    OUTPUT,
    SPEC_KEY,
    STEP_KEY,
    OnnxNetwork,
    input_names,
)
from learn.networks.base import DepthNet
from learn.networks.no_init import build_with_weights

OPSET = 18
# Relative depth difference to the checkpoint (99th percentile of the pixels) above which an export is refused.
TOLERANCE = 1e-3
# Largest batch the exported file accepts (torch.export needs a bound; far above what inference feeds).
MAX_BATCH = 1024


class FirstDisparity(nn.Module):
    """A depth network reduced to its prediction: ``(image[, sparse_depth[, K]]) -> disparity`` (B, 1, H, W)."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None, K: Tensor | None = None) -> Tensor:
        return self.network(image, sparse_depth, K)[0]


@dataclass(frozen=True)
class ExportReport:
    """An exported file: its spec and step, opset, size in bytes, and the relative depth difference
    between ONNX Runtime and the checkpoint on the example frames (99th percentile and largest)."""

    path: Path
    spec: ModelSpec
    step: int
    opset: int
    size_bytes: int
    depth_rel_p99: float
    depth_rel_max: float


def example_inputs(spec: ModelSpec, batch: int = 2, seed: int = 0) -> tuple[Tensor, ...]:
    """Frames to trace and check an export with: (B, 3, H, W) random images in [0, 1] and, for a LiDAR
    network, (B, 1, H, W) sparse depth shaped like a few-beam scan (returns on ``spec.beams`` rows of
    the lower half, one pixel in three, 2-60 m), with a dense 2-60 m prior channel for a network that
    takes one, and (B, 3, 3) intrinsics of a KITTI-like camera at (H, W) for one that reads them."""
    g = torch.Generator().manual_seed(seed)
    h, w = spec.height, spec.width
    image = torch.rand(batch, 3, h, w, generator=g)
    if not spec.needs_lidar:
        return (image,)
    sparse = torch.zeros(batch, 1, h, w)
    rows = torch.linspace(h // 2, h - 1, max(spec.beams, 1)).long()
    sparse[:, :, rows, ::3] = 2 + 58 * torch.rand(batch, 1, len(rows), len(range(0, w, 3)), generator=g)
    if spec.needs_prior:
        # The classical completion channel: dense, 2-60 m.
        sparse = torch.cat([sparse, 2 + 58 * torch.rand(batch, 1, h, w, generator=g)], dim=1)
    if not spec.needs_intrinsics:
        return image, sparse
    # KITTI's colour camera at this size: fx ~ 0.58 W, fy ~ 1.92 H, principal point near the centre.
    K = torch.tensor([[0.58 * w, 0.0, 0.5 * w], [0.0, 1.92 * h, 0.5 * h], [0.0, 0.0, 1.0]])
    return image, sparse, K.expand(batch, 3, 3).clone()


def export_onnx(ckpt: Checkpoint, out: str | Path, opset: int = OPSET, tolerance: float = TOLERANCE) -> ExportReport:
    """Write the network of ``ckpt`` to ``out`` (atomically) as ONNX; see the module docstring.

    ValueError when ONNX Runtime's depth differs from the checkpoint's by more than ``tolerance``, or
    when the exporter's packages (the "export" extra: onnx, onnxscript) are not installed.
    """
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch.onnx.export(dynamo=True) imports it; say so before tracing)
    except ImportError as exc:
        raise ValueError(f"exporting needs {exc.name}: pip install 'lidartouch[export]'") from None

    spec = ckpt.spec
    network = build_with_weights(spec.build, ckpt.model)
    model = FirstDisparity(network).eval()
    args = example_inputs(spec)
    names = input_names(spec)
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    # The exporter logs every optional torchvision operator it does not find; none is used here.
    onnx_log = logging.getLogger("torch.onnx")
    level = onnx_log.level
    onnx_log.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # deprecations inside the exporter, not ours
            warnings.filterwarnings("ignore", message="# The axis name")
            program = torch.onnx.export(model, args, dynamo=True, opset_version=opset, input_names=names,
                                        output_names=[OUTPUT], dynamic_shapes=tuple({0: batch} for _ in names),
                                        verbose=False, report=False)
    finally:
        onnx_log.setLevel(level)
    proto = program.model_proto
    step = 0 if ckpt.state is None else ckpt.state.step
    onnx.helper.set_model_props(proto, {FORMAT_KEY: FORMAT, SPEC_KEY: jsonio.dumps(spec.as_dict()),
                                        STEP_KEY: str(step)})
    onnx.checker.check_model(proto, full_check=True)
    data = proto.SerializeToString()
    p99, worst = _agreement(network, model, args, data)
    if not p99 <= tolerance:
        raise ValueError(f"ONNX Runtime's depth differs from the checkpoint's by {p99:.2e} (relative, 99th "
                         f"percentile), more than {tolerance:g}: not written")
    atomic_write_bytes(out, data)
    return ExportReport(Path(out), spec, step, opset, len(data), p99, worst)


def _agreement(network: DepthNet, model: nn.Module, args: tuple[Tensor, ...], data: bytes) -> tuple[float, float]:
    """The relative depth difference (``network.depth`` of the disparities) between the ONNX bytes and
    ``model`` on ``args`` (batch 2) and on their first frame (batch 1): the larger 99th percentile of the
    two, and the largest."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        path.write_bytes(data)
        onnx_net = OnnxNetwork.load(path)
        p99 = worst = 0.0
        for batch in (args, tuple(a[:1] for a in args)):
            with torch.no_grad():
                want = network.depth(model(*batch)).numpy()
                got = network.depth(onnx_net(*batch)[0]).numpy()
            rel = np.abs(got - want) / want
            p99, worst = max(p99, float(np.percentile(rel, 99))), max(worst, float(rel.max()))
        return p99, worst
