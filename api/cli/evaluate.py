"""``lidartouch evaluate``: Eigen metrics and CDR of a checkpoint on a drive."""

from __future__ import annotations

import argparse
from pathlib import Path

from api.cli.common import print_json, print_table, progress_bar
from geoservice.drive import open_drive
from learn.evaluate import evaluate_drive
from learn.evaluation.cdr import plot_cdr, write_cdr_csv
from learn.evaluation.metrics import METRIC_NAMES
from learn.inference import DepthPredictor


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Predict every frame of a drive (with its LiDAR when the model takes it) and compare with the "
                     "ground truth: KITTI depth PNGs when the drive has them, else its 64-beam scan projected into "
                     "the image. Garg crop, 1e-3 < gt < 80 m. Prints the Eigen metrics without and with per-image "
                     "median rescaling, the median scale ratio, and CDR(tau) from the drive's instance masks.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--drive", required=True)
    p.add_argument("--gt", choices=["auto", "png", "scan"], default="auto", help="ground truth (default auto)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", help="folder for cdr.csv and cdr.png")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", "-q", action="store_true")
    p.set_defaults(func=run)


def print_depth_evaluation(result) -> None:
    rows = []
    for label, s in (("metric", result.metric), ("rescaled", result.rescaled)):
        rows.append([label, *(f"{getattr(s, k):.3f}" for k in METRIC_NAMES), f"{s.scale_ratio_median:.3f}", s.count])
    print_table(rows, ["", *METRIC_NAMES, "scale", "images"])
    cdr = result.cdr
    print(f"CDR over {result.cdr_masks} masks: " + ", ".join(f"{t:.1f}: {100 * v:.1f}%" for t, v in cdr.items()))


def run(args: argparse.Namespace) -> int:
    predictor = DepthPredictor.load(args.checkpoint, args.device)
    drive = open_drive(args.drive)
    frames = sorted(set(drive.image_frames) & set(drive.scan_frames))
    with progress_bar(len(frames), "evaluate", args.quiet or args.json) as advance:
        result = evaluate_drive(predictor, drive, frames, args.gt, advance)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_cdr_csv(out / "cdr.csv", {Path(args.checkpoint).stem: result.cdr})
        plot_cdr(out / "cdr.png", {Path(args.checkpoint).stem: result.cdr})
    if args.json:
        print_json(result.as_dict())
    else:
        print_depth_evaluation(result)
    return 0
