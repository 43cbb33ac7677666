"""``lidartouch evaluate``: Eigen metrics and CDR of a checkpoint on a drive or on a KITTI split."""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from api.cli.common import CommandError, add_inference_options, announce, print_json, print_table, progress_bar
from geoservice.depth.accumulate import Window
from geoservice.depth.completion import METHODS
from geoservice.errors import DataError
from geoservice.kitti.drive import Drive, open_drive
from geoservice.poses.drive_poses import POSE_SOURCES, drive_trajectory
from learn.data.ground_truth import GT_SOURCES
from learn.data.splits import samples_from_split
from learn.deploy.inference import DepthPredictor
from learn.evaluation.accumulated_input import AccumulatedInputPredictor
from learn.evaluation.cdr import plot_cdr, write_cdr_csv
from learn.evaluation.classical import AccumulatedClassicalPredictor, ClassicalPredictor
from learn.evaluation.evaluate import Evaluation, evaluate_each, write_per_frame_csv
from learn.evaluation.metrics import METRIC_NAMES

# The paper's Table 3 headings of METRIC_NAMES.
TABLE_HEADINGS = ("AbsRel", "SqRel", "RMSE", "RMSElog", "d1", "d2", "d3")


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Predict frames (with their LiDAR when the model takes it) and compare with the ground truth: "
                     "every frame of --drive, or exactly the frames of --split under --kitti-root (the Eigen test "
                     "split: ../shared/data/splits/eigen_test_files.txt or the filtered one). Ground truth: "
                     "'improved' = KITTI's annotated depth PNGs (in the drive's proj_depth/, or under --gt-root's "
                     "train/ and val/ as KITTI ships them), 'velodyne' = the frame's 64-beam scan projected into the "
                     "image (camera z, the original Eigen protocol), 'auto' = improved where the frame has it. Garg "
                     "crop, 1e-3 < gt < 80 m, averaged over frames with ground truth (the others are counted and "
                     "listed). Prints the Eigen metrics without rescaling (metric models) and with per-image median "
                     "rescaling, the median scale ratio, and CDR(tau) where instance masks exist; then, on the same "
                     "frames, the classical completions of the same N-beam input (ring interpolation with and without "
                     "the ground plane, nearest fill: no learning), the baseline the model must beat.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--drive", help="evaluate every frame of this drive that has an image and a scan")
    src.add_argument("--kitti-root", help="KITTI raw root holding date/drive folders (with --split)")
    p.add_argument("--checkpoint", required=True,
                   help="a checkpoint (.pt) written by train, or a .onnx written by export (run by ONNX Runtime)")
    p.add_argument("--split", help="split file (Eigen 'date/drive/image_02/data/N.png' lines) of the frames to "
                                   "evaluate, with --kitti-root")
    p.add_argument("--gt-root", help="KITTI's annotated depth tree (data_depth_annotated, holding train/ and val/)")
    p.add_argument("--gt", choices=GT_SOURCES, default="auto", help="ground truth (default auto)")
    add_inference_options(p)
    p.add_argument("--out", help="folder for per_frame.csv, and cdr.csv and cdr.png where instance masks exist")
    p.add_argument("--json", action="store_true", help="print the results as JSON (classical rows: 'classical')")
    p.add_argument("--no-classical", action="store_true", help="skip the classical completions")
    p.add_argument("--accumulate", metavar="P[:F]",
                   help="add the classical row of each frame's beams with those of its P frames before (and F after), "
                        "moved into it with the drive's poses and filtered (lidartouch complete --accumulate)")
    p.add_argument("--pose-cache", metavar="FILE", help="with --accumulate: the pose cache of the drives (default: "
                                                        "one built per drive, into --out when given)")
    p.add_argument("--poses", choices=POSE_SOURCES, default="cache",
                   help="with --accumulate: the project's own poses (default) or the drives' reference poses")
    p.add_argument("--quiet", "-q", action="store_true")
    p.set_defaults(func=run)


def print_depth_evaluation(result: Evaluation) -> None:
    rows = []
    for label, s in (("metric", result.metric), ("median-rescaled", result.rescaled)):
        rows.append([label, *(f"{getattr(s, k):.3f}" for k in METRIC_NAMES), f"{s.scale_ratio_median:.3f}", s.count])
    print_table(rows, ["", *TABLE_HEADINGS, "scale", "frames"])
    if result.cdr_masks:
        print(f"CDR over {result.cdr_masks} masks: "
              + ", ".join(f"{t:.1f}: {100 * v:.1f}%" for t, v in result.cdr.items()))
    if result.no_gt:
        listed = ", ".join(f"{d} {f}" for d, f in result.no_gt[:5])
        print(f"{len(result.no_gt)} frames without ground truth, not evaluated: {listed}"
              + (", ..." if len(result.no_gt) > 5 else ""))


def print_classical(results: dict[str, Evaluation]) -> None:
    rows = [[label, *(f"{getattr(r.metric, k):.3f}" for k in METRIC_NAMES), f"{r.metric.scale_ratio_median:.3f}",
             r.metric.count] for label, r in results.items()]
    print_table(rows, ["classical (no learning), metric", *TABLE_HEADINGS, "scale", "frames"])


def _evaluate(args, predictors: list) -> list[Evaluation]:
    """Each of ``predictors`` on the frames of --drive or --split, each frame read once for all."""
    quiet = args.quiet or args.json
    if args.drive:
        if args.split:
            raise CommandError("--split goes with --kitti-root, not --drive")
        drive = open_drive(args.drive, args.gt_root)
        items = [(drive, f) for f in drive.paired_frames]
        if not items:
            raise DataError(drive.path, "has no frame with both an image and a scan to evaluate")
    else:
        if not args.split:
            raise CommandError("--kitti-root needs --split")
        found = samples_from_split(args.split, args.kitti_root, (), args.gt_root)
        line = found.report(f"split {args.split}")
        if line:
            print(f"lidartouch evaluate: warning: {line}", file=sys.stderr)
        if not found.samples:
            raise CommandError(f"none of the frames of {args.split} is under {args.kitti_root}")
        items = found.items
    with progress_bar(len(items), "evaluate", quiet) as advance:
        return evaluate_each(predictors, items, args.gt, advance)


def _poses_of(args: argparse.Namespace) -> Callable[[Drive], dict]:
    """T_world_cam per frame of a drive, read from --pose-cache or built per drive as it meets them."""
    def poses_of(drive: Drive) -> dict:
        into = None
        if args.pose_cache is None and args.poses == "cache":   # a cache is built only where none is read
            builds = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="lidartouch-poses-"))
            into = builds / f"poses-{drive.path.name}.sqlite"
        return drive_trajectory(drive, args.poses, args.pose_cache, into)

    return poses_of


def _accumulated_predictor(args: argparse.Namespace, beams: int) -> AccumulatedClassicalPredictor:
    """The classical row of ``--accumulate``, its poses read or built per drive as it meets them."""
    try:
        window = Window.parse(args.accumulate)
    except ValueError as exc:
        raise CommandError(f"--accumulate: {exc}") from None
    return AccumulatedClassicalPredictor(window, _poses_of(args), beams)


def run(args: argparse.Namespace) -> int:
    predictor = DepthPredictor.load(args.checkpoint, args.device, args.precision, args.compile)
    announce(predictor)
    beams = predictor.spec.beams if predictor.needs_lidar else 4
    classical = [] if args.no_classical else [ClassicalPredictor(m, beams) for m in METHODS]
    if args.accumulate is not None:
        classical.append(_accumulated_predictor(args, beams))
    # A network fed past frames' beams (data.input_accumulate) is given each frame's window.
    fed = AccumulatedInputPredictor(predictor, _poses_of(args)) if predictor.spec.input_accumulate else predictor
    result, *baselines = _evaluate(args, [fed, *classical])
    by_label = {c.label: r for c, r in zip(classical, baselines, strict=True)}
    if not result.frames:
        raise CommandError(f"none of the {len(result.no_gt)} frames has {args.gt} ground truth "
                           f"(first: {result.no_gt[0][0]} {result.no_gt[0][1]}); see --gt and --gt-root")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_per_frame_csv(out / "per_frame.csv", result)
        if result.cdr_masks:
            write_cdr_csv(out / "cdr.csv", {Path(args.checkpoint).stem: result.cdr})
            plot_cdr(out / "cdr.png", {Path(args.checkpoint).stem: result.cdr})
    if args.json:
        print_json({**result.as_dict(), "classical": {k: r.metric.as_dict() for k, r in by_label.items()}})
    else:
        print_depth_evaluation(result)
        if by_label:
            print_classical(by_label)
    return 0
