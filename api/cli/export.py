"""``lidartouch export``: a checkpoint's depth network as an ONNX file that predict, evaluate and serve run."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from api.cli.common import CommandError
from geoservice.kitti.drive import open_drive
from learn.checkpoint import load_checkpoint
from learn.deploy.export import OPSET, TOLERANCE, export_onnx
from learn.deploy.inference import DepthPredictor
from learn.deploy.int8_cpu import TARGETS
from learn.deploy.onnx_network import input_names, is_onnx_path
from learn.deploy.quantize import DEFAULT_FRAMES, INT8_TOLERANCE, check_calibration_drive, quantize_int8
from learn.networks.depth_net import DISPLAY_NAMES


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Export the depth network of a checkpoint to ONNX (fp32, any batch, at the checkpoint's "
                     "training size): inputs 'image' (B, 3, H, W) in [0, 1] and, for a LiDAR network, "
                     "'sparse_depth' (B, 1, H, W) in metres with 0 = no return (ACMNet also 'intrinsics' "
                     "(B, 3, 3), px, at that size); output 'disparity' (B, 1, H, W). The checkpoint's spec is "
                     "stored in the file's metadata, so `predict`, "
                     "`evaluate` and `serve` (LIDARTOUCH_CHECKPOINT) take the .onnx wherever they take a "
                     "checkpoint and run it with ONNX Runtime. The file is checked with onnx.checker and run "
                     f"beside the checkpoint before it is written (depth within {TOLERANCE:g}, relative, at p99).")
    p.add_argument("--checkpoint", required=True,
                   help="a lidartouch checkpoint (.pt); with --int8 also an fp32 .onnx written by export, quantised "
                        "as it is")
    p.add_argument("--out", required=True, help="the ONNX file to write (.onnx)")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")
    p.add_argument("--int8", action="store_true",
                   help="write the network statically quantised to int8 (ONNX Runtime's quantiser: int8 weights per "
                        "channel, uint8 activations; the disparity heads and the first layer of each input kept in "
                        "fp32), calibrated on real frames of --calibration-drive and compared with fp32 on others "
                        "(the summary is in the file's metadata)")
    p.add_argument("--calibration-drive", help="with --int8: a KITTI drive (raw or odometry folder) to calibrate on")
    p.add_argument("--int8-tolerance", type=float, default=100 * INT8_TOLERANCE, metavar="PERCENT",
                   help=f"with --int8: the largest depth difference to fp32 at p99 of the compared frames that is "
                        f"written (default {100 * INT8_TOLERANCE:g} %%)")
    p.add_argument("--int8-target", choices=("auto", *TARGETS), default="auto",
                   help="with --int8: the CPUs the file is for. vnni: 8-bit weights, for x86 CPUs with VNNI or AMX "
                        "(elsewhere ONNX Runtime's int8 sums can saturate: wrong depth); portable: 7-bit weights, "
                        "right on every CPU (a file made on one machine to serve on others); auto (default): vnni "
                        "where this CPU has VNNI, else portable. The choice and this CPU go into the metadata")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                   help=f"with --int8: calibration frames, spread over the drive (default {DEFAULT_FRAMES})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not str(args.out).lower().endswith(".onnx"):
        raise CommandError("--out must end in .onnx (predict, evaluate and serve tell the formats apart by it)")
    if args.int8 != bool(args.calibration_drive):
        raise CommandError("--int8 and --calibration-drive go together (int8 is calibrated on real frames)")
    if is_onnx_path(args.checkpoint):
        if not args.int8:
            raise CommandError("--checkpoint is already an .onnx export: give --int8 to quantise it, or a .pt")
        return _int8(args, DepthPredictor.load(args.checkpoint), Path(args.checkpoint))
    ckpt = load_checkpoint(args.checkpoint)
    spec = ckpt.spec
    if args.int8:
        check_calibration_drive(open_drive(args.calibration_drive), spec)
    print(f"exporting {DISPLAY_NAMES[spec.arch]} {spec.height}x{spec.width} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = Path(tmp) / "fp32.onnx" if args.int8 else Path(args.out)
        try:
            report = export_onnx(ckpt, fp32_path, args.opset)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        inputs = ", ".join(input_names(spec))
        print(f"{report.path}: {DISPLAY_NAMES[spec.arch]} at {spec.height}x{spec.width} ({inputs} -> disparity), "
              f"step {report.step}, opset {report.opset}, {report.size_bytes / 1e6:.1f} MB; onnx.checker passed; ONNX "
              f"Runtime's depth against the checkpoint's: {report.depth_rel_p99:.1e} relative at p99, "
              f"{report.depth_rel_max:.1e} at most; {time.perf_counter() - t0:.0f} s")
        if args.int8:
            _int8(args, DepthPredictor.load(fp32_path), fp32_path)
    return 0


def _int8(args: argparse.Namespace, fp32: DepthPredictor, fp32_path: Path) -> int:
    """Quantise the fp32 export ``fp32_path`` (loaded as ``fp32``) into ``args.out``."""
    drive = open_drive(args.calibration_drive)
    check_calibration_drive(drive, fp32.spec)
    print(f"calibrating int8 on {args.frames} frames of {drive.name} ...", file=sys.stderr, flush=True)
    try:
        q = quantize_int8(fp32_path, args.out, fp32, drive, args.frames, args.int8_tolerance / 100,
                          target=args.int8_target)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    print(f"{args.out}: int8 for {'CPUs with VNNI' if q.target == 'vnni' else 'every CPU'} (target {q.target}, "
          f"{q.weight_bits}-bit weights, made on {q.made_on}), {q.size_bytes / 1e6:.1f} MB, "
          f"calibrated on {len(q.frames)} frames of {q.drive}; "
          f"kept in fp32: {', '.join(q.fp32_nodes) or 'nothing'} (first layers, heads)"
          f"{'' if not q.measured else ', ' + ', '.join(q.measured) + ' (measured too lossy)'}; "
          f"depth against fp32 on {len(q.compared)} other "
          f"frames: {100 * q.depth_rel_median:.2f} % median, {100 * q.depth_rel_p99:.2f} % at p99")
    return 0
