"""``lidartouch export``: a checkpoint's depth network as an ONNX file that predict, evaluate and serve run."""

from __future__ import annotations

import argparse
import sys
import time

from api.cli.common import CommandError
from learn.checkpoint import load_checkpoint
from learn.export import OPSET, TOLERANCE, export_onnx
from learn.networks.depth_net import DISPLAY_NAMES
from learn.onnx_network import input_names


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Export the depth network of a checkpoint to ONNX (fp32, any batch, at the checkpoint's "
                     "training size): inputs 'image' (B, 3, H, W) in [0, 1] and, for a LiDAR network, "
                     "'sparse_depth' (B, 1, H, W) in metres with 0 = no return (ACMNet also 'intrinsics' "
                     "(B, 3, 3), px, at that size); output 'disparity' (B, 1, H, W). The checkpoint's spec is "
                     "stored in the file's metadata, so `predict`, "
                     "`evaluate` and `serve` (LIDARTOUCH_CHECKPOINT) take the .onnx wherever they take a "
                     "checkpoint and run it with ONNX Runtime. The file is checked with onnx.checker and run "
                     f"beside the checkpoint before it is written (depth within {TOLERANCE:g}, relative, at p99).")
    p.add_argument("--checkpoint", required=True, help="a lidartouch checkpoint (.pt)")
    p.add_argument("--out", required=True, help="the ONNX file to write (.onnx)")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not str(args.out).lower().endswith(".onnx"):
        raise CommandError("--out must end in .onnx (predict, evaluate and serve tell the formats apart by it)")
    ckpt = load_checkpoint(args.checkpoint)
    spec = ckpt.spec
    print(f"exporting {DISPLAY_NAMES[spec.arch]} {spec.height}x{spec.width} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        report = export_onnx(ckpt, args.out, args.opset)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    inputs = ", ".join(input_names(spec))
    print(f"{report.path}: {DISPLAY_NAMES[spec.arch]} at {spec.height}x{spec.width} ({inputs} -> disparity), step "
          f"{report.step}, opset {report.opset}, {report.size_bytes / 1e6:.1f} MB; onnx.checker passed; ONNX Runtime's "
          f"depth against the checkpoint's: {report.depth_rel_p99:.1e} relative at p99, {report.depth_rel_max:.1e} "
          f"at most; {time.perf_counter() - t0:.0f} s")
    return 0
