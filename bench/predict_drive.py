"""``lidartouch predict --drive`` as a user runs it, beside the network's own frame rate.

For each model file: the whole command in its own process (start-up, loading, every frame decoded,
its scan projected, the network, the PNGs written), its frames/s with and without the start-up (the
run's own figure, from predict.json), and the network alone on the same frames' inputs in this
process, nothing else running (median forward). The ratio run / network-alone is the goal's figure
(>= 0.9). Default model: an untrained Monodepth2-L at 192x640 (speed needs no training).

    python bench/predict_drive.py [--checkpoint A.pt,B.onnx] [--frames 0:39] [--drive DIR] [--precision fp32]
        [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from common import real_drive_path, untrained_checkpoint

from geoservice.kitti.drive import open_drive
from learn.deploy.inference import DepthPredictor
from learn.precision import autocast


def network_alone_fps(path: Path, drive, frames: list[int], precision: str) -> float:
    """Frames/s of the network's forward alone on the inputs of ``frames`` (made beforehand)."""
    p = DepthPredictor.load(path, "cpu", precision)
    inputs = [p.drive_inputs(drive, f) for f in frames]
    times = []
    with torch.inference_mode(), autocast(p.device, p.dtype):
        p.network(*inputs[0])
        for x in inputs:
            t0 = time.perf_counter()
            p.network(*x)
            times.append(time.perf_counter() - t0)
    return 1.0 / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="comma-separated model files (.pt / .onnx); default: an untrained "
                                         "Monodepth2-L at 192x640")
    ap.add_argument("--drive", default=None, help="default: the shared KITTI raw drive")
    ap.add_argument("--frames", default="0:39")
    ap.add_argument("--precision", default="auto", help="the command's --precision (default auto, its default)")
    ap.add_argument("--rounds", type=int, default=3, help="runs of the command per model (default 3; the median ratio)")
    args = ap.parse_args()
    drive_path = Path(args.drive) if args.drive else real_drive_path()
    drive = open_drive(drive_path)
    first, last = (int(v) for v in args.frames.split(":"))
    frames = list(range(first, last + 1))
    exe = str(Path(sys.executable).with_name("lidartouch"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = ([Path(m) for m in args.checkpoint.split(",")] if args.checkpoint else
                  [untrained_checkpoint("monodepth2l", 192, 640, tmp / "md2l_192x640.pt")])
        print(f"{drive.name}, frames {args.frames} ({len(frames)}); {torch.get_num_threads()} CPU threads")
        print(f"{'model':28s} {'path':44s} {'command s':>9s} {'fps cmd':>8s} {'fps run':>8s} {'in run':>8s} "
              f"{'fps net':>8s} {'run/net':>7s} {'start-up s':>10s}")
        print("fps cmd: frames / whole command; fps run: the run without start-up (predict.json); in run: the "
              "network's own rate inside the run; fps net: the network alone, nothing else running (the mean "
              "of before and after the command); start-up: the command's seconds before its first frame and "
              "after its last (interpreter, imports, model, warm-up)")
        for model in models:
            ratios = []
            for k in range(args.rounds):
                row, ratio = one_round(exe, model, drive, drive_path, frames, args, tmp / f"out_{model.stem}_{k}")
                ratios.append(ratio)
                print(row, flush=True)
            print(f"{model.name}: run/net median of {args.rounds} rounds {statistics.median(ratios):.2f}")


def one_round(exe: str, model: Path, drive, drive_path: Path, frames: list[int], args, out: Path
              ) -> tuple[str, float]:
    """The command once, between two measures of the network alone (this machine's pace drifts by a
    tenth from minute to minute: the ratio is taken against their mean); its table row and ratio."""
    net_before = network_alone_fps(model, drive, frames, args.precision)
    t0 = time.perf_counter()
    done = subprocess.run([exe, "predict", "--checkpoint", str(model), "--drive", str(drive_path), "--frames",
                           args.frames, "--out", str(out), "--quiet", "--precision", args.precision],
                          capture_output=True, text=True)
    whole = time.perf_counter() - t0
    if done.returncode:
        sys.exit(done.stderr)
    run = json.loads((out / "predict.json").read_text())
    path = done.stderr.strip().splitlines()[0].split("; ", 1)[-1].split(" on ", 1)[-1]
    net = (net_before + network_alone_fps(model, drive, frames, args.precision)) / 2
    ratio = run["frames_per_s"] / net
    row = (f"{model.name:28s} {path[:44]:44s} {whole:9.1f} {len(frames) / whole:8.2f} {run['frames_per_s']:8.2f} "
           f"{run['network_frames_per_s']:8.2f} {net:8.2f} {ratio:7.2f} {whole - run['seconds']:10.2f}")
    return row, ratio

if __name__ == "__main__":
    main()
