"""Depth inference speed, per path: eager fp32 (the reference) against the default fast path of
`predict`, `evaluate` and the service (`--precision auto`: channels-last + bf16 autocast where the CPU
computes bf16 natively), the same through torch.compile (`--compile`), the network exported to
ONNX and run by ONNX Runtime (`lidartouch export`, CPU provider), and that file quantised to int8
(`lidartouch export --int8`, calibrated on 16 frames of the shared drive), for Monodepth2-L and the
other networks, at 96x320, 192x640 and 384x1280. ``--checkpoint``: a trained checkpoint instead of
seeded weights (its own arch and size), for the accuracy of int8 on weights that mean something.

Per row: ms per frame of the whole `DepthPredictor.predict` of a real 1242x375 frame with its 4-beam
LiDAR (resize, network, upsampling, depth), of the network alone at the training size, and the relative
depth difference of the path to eager fp32 (median and p99 over the frame's pixels). Networks are
initialised from a fixed seed (speed and the fp32 agreement do not need trained weights). One
process, every path on the same frame, timed side by side: --rounds rounds in each of which every
path runs a warm-up and --repeat timed calls (bench/common.median_ms_in_rounds), the median of the
rounds' medians.

    python bench/inference.py [--archs monodepth2l,s2d,...] [--sizes 96x320,192x640,384x1280] [--repeat 5]
                              [--rounds 3] [--no-compile] [--no-onnx] [--checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from common import median_ms_in_rounds, real_drive_path, untrained

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.drive import open_drive
from learn.checkpoint import load_checkpoint
from learn.deploy.export import export_onnx
from learn.deploy.inference import DepthPredictor, use_available_cpus
from learn.deploy.quantize import quantize_int8
from learn.networks.depth_net import ARCHS, DISPLAY_NAMES
from learn.precision import autocast

# The frame of the shared drive every path predicts.
FRAME = 10
# (label, precision, compile, backend)
PATHS = (("eager fp32", "fp32", False, "pytorch"), ("default (auto)", "auto", False, "pytorch"),
         ("auto + compile", "auto", True, "pytorch"), ("onnxruntime", "fp32", False, "onnx"),
         ("onnxruntime int8", "fp32", False, "int8"))


def predictor(ckpt, precision: str, compiled: bool, backend: str, tmp: Path, drive) -> DepthPredictor:
    name = f"{ckpt.spec.arch}_{ckpt.spec.height}x{ckpt.spec.width}"
    if backend in ("onnx", "int8"):
        path = tmp / f"{name}.onnx"
        if not path.exists():
            export_onnx(ckpt, path)
        if backend == "int8":
            path8 = tmp / f"{name}.int8.onnx"
            if not path8.exists():
                quantize_int8(path, path8, DepthPredictor.load(path), drive)
            path = path8
        return DepthPredictor.load(path, "cpu", precision)
    return DepthPredictor.from_checkpoint(ckpt, "cpu", "", precision, compiled)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--archs", default=",".join(ARCHS))
    ap.add_argument("--sizes", default="96x320,192x640,384x1280")
    ap.add_argument("--repeat", type=int, default=5, help="timed calls of a path in a row, each round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of every path in turn")
    ap.add_argument("--no-compile", action="store_true", help="leave out the torch.compile rows (~40 s each)")
    ap.add_argument("--no-onnx", action="store_true", help="leave out the ONNX Runtime rows")
    ap.add_argument("--checkpoint", help="a trained checkpoint: its arch and size only (--archs, --sizes unused)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run(args, Path(tmp))


def run(args: argparse.Namespace, tmp: Path) -> None:
    threads = use_available_cpus()
    drive = open_drive(real_drive_path())
    image = drive.image(FRAME)
    sparse = frame_sparse_depth(drive, FRAME, SparsifyParams(beams=4))[0]
    K = drive.calibration.K
    print(f"frame {drive.name} {FRAME} ({image.shape[1]}x{image.shape[0]}) with 4-beam LiDAR; CPU, {threads} threads; "
          f"median of {args.rounds} rounds of {args.repeat} calls, every path in turn")
    print("x fp32: the eager fp32 network alone over the path's whole predict (> 1: the whole predict is faster)")
    print(f"{'network':14} {'size':9} {'path':15} {'predict ms':>10} {'network ms':>10} {'x fp32':>7} "
          f"{'diff med %':>10} {'diff p99 %':>10}")
    if args.checkpoint:
        trained = load_checkpoint(args.checkpoint)
        cases = [(trained.spec.arch, f"{trained.spec.height}x{trained.spec.width}", trained)]
    else:
        cases = [(a, size, None) for a in args.archs.split(",") for size in args.sizes.split(",")]
    for arch, size, ckpt in cases:
        h, w = (int(v) for v in size.split("x"))
        ckpt = ckpt or untrained(arch, h, w)
        paths = {label: predictor(ckpt, precision, compiled, backend, tmp, drive)
                 for label, precision, compiled, backend in PATHS
                 if not ((compiled and args.no_compile) or (backend in ("onnx", "int8") and args.no_onnx))}
        timed = {}
        for label, p in paths.items():
            inputs = p.drive_inputs(drive, FRAME)

            def network(p=p, inputs=inputs):
                with torch.inference_mode(), autocast(p.device, p.dtype):
                    p.network(*inputs)

            timed[(label, "predict")] = lambda p=p: p.predict(image, sparse, K)
            timed[(label, "network")] = network
        ms = median_ms_in_rounds(timed, args.rounds, args.repeat)
        fp32_network_ms = ms[(PATHS[0][0], "network")]
        ref = paths[PATHS[0][0]].predict(image, sparse, K)
        for label, p in paths.items():
            whole, net = ms[(label, "predict")], ms[(label, "network")]
            rel = 100 * np.abs(p.predict(image, sparse, K) - ref) / ref
            print(f"{DISPLAY_NAMES[arch]:14} {size:9} {label:15} {whole:10.1f} {net:10.1f} "
                  f"{fp32_network_ms / whole:7.2f} {np.median(rel):10.3f} {np.percentile(rel, 99):10.3f}",
                  flush=True)

if __name__ == "__main__":
    main()
