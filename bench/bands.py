"""Where a model's depth gains or loses against the classical completion of its own LiDAR input: AbsRel
of both by image band (between the top and the lowest in-image ring, above the top ring, below the
lowest) and on the pixels near a depth edge, against the 64-beam scan (Garg crop, 1e-3 < gt < 80 m,
predictions clamped to the same range, no rescaling).

    python bench/bands.py --checkpoint RUN/checkpoints/best.pt --drive ../shared/data/kitti_odometry/sequences/10 \
        [--drive ANOTHER ...] [--method ground] [--accumulate 5:5 --pose-cache RUN/poses.sqlite]

With --accumulate P:F, each band also gets the coverage of the accumulated LiDAR targets a training on
that window supervises with (docs/training.md#the-cpu-recipe-accumulated-lidar-targets): the share of the band's
64-beam pixels that a target lands on, beside the share that frame t's own beams land on.

A pixel is near a depth edge when the 64-beam depth, nearest-filled, varies by more than 15 % (in
log depth) within 7x7 pixels of it.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from api.cli.common import print_table
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams, accumulated_map, accumulated_returns
from geoservice.depth.completion import METHODS, complete, nearest_fill, ring_profiles
from geoservice.depth.sparsify import SparsifyParams
from geoservice.kitti.drive import Drive, open_drive
from geoservice.poses.drive_poses import drive_trajectory
from learn.config import TARGET_FILTERS
from learn.data.ground_truth import find_ground_truth
from learn.deploy.inference import DepthPredictor
from learn.evaluation.metrics import MAX_DEPTH, MIN_DEPTH, evaluation_mask

EDGE_WINDOW = 7
EDGE_LOG_RATIO = 0.15


def near_edges(gt: np.ndarray) -> np.ndarray:
    """(H, W) bool: within EDGE_WINDOW of a depth jump of the nearest-filled ground truth."""
    dense = np.log(np.clip(nearest_fill(gt), MIN_DEPTH, None))
    kernel = np.ones((EDGE_WINDOW, EDGE_WINDOW), np.uint8)
    return (cv2.dilate(dense, kernel) - cv2.erode(dense, kernel)) > EDGE_LOG_RATIO


def targets_map(drive: Drive, frame: int, poses: dict | None, params: AccumulateParams | None,
                beams: int, size: tuple[int, int]) -> np.ndarray | None:
    """(H, W) metres of frame's accumulated LiDAR targets (0 = none), None without a window."""
    if params is None or frame not in poses:
        return None
    return accumulated_map(accumulated_returns(drive, frame, poses, params, SparsifyParams(beams=beams)).returns, size)


def band_masks(gt: np.ndarray, sd) -> dict[str, np.ndarray]:
    """The evaluated pixels of each band of a frame whose in-image rings ``sd`` gives."""
    valid = evaluation_mask(gt)
    h, w = gt.shape
    ok = np.isfinite(sd.z) & (sd.z > 0)
    ring_rows, _ = ring_profiles(sd.uv[ok], sd.z[ok], sd.rings[ok], w)
    top, low = ring_rows[0], ring_rows[-1]
    v = np.arange(h, dtype=np.float64)[:, None]
    return {"all": valid, "between rings": valid & (v >= top) & (v <= low),
            "above top ring": valid & (v < top), "below lowest ring": valid & (v > low),
            "near a depth edge": valid & near_edges(gt)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--drive", action="append", required=True)
    ap.add_argument("--method", choices=METHODS, default="ground", help="classical completion (default ground)")
    ap.add_argument("--accumulate", help="P:F, the targets' window: their coverage of each band")
    ap.add_argument("--pose-cache", help="with --accumulate: the pose cache holding the drives' poses")
    ap.add_argument("--filters", default=",".join(TARGET_FILTERS),
                    help="with --accumulate: the targets' filters, as the run's data.accumulate_filters "
                         f"(default theirs, {','.join(TARGET_FILTERS)})")
    args = ap.parse_args()
    predictor = DepthPredictor.load(args.checkpoint)
    params = None if args.accumulate is None else AccumulateParams(Window.parse(args.accumulate),
                                                                 tuple(args.filters.split(",")))
    table = []
    for path in args.drive:
        drive = open_drive(path)
        poses = None if params is None else drive_trajectory(drive, "cache", args.pose_cache)
        err: dict[str, list[list[np.ndarray]]] = {}
        hit: dict[str, list[int]] = {}
        for f in drive.paired_frames:
            gt, _ = find_ground_truth(drive, f, "auto")
            sd = predictor.drive_lidar(drive, f, always=True)
            learned = np.clip(predictor.predict(drive.image(f), sd, drive.calibration.K), MIN_DEPTH, MAX_DEPTH)
            classical = np.clip(complete(sd, args.method), MIN_DEPTH, MAX_DEPTH)
            targets = targets_map(drive, f, poses, params, predictor.spec.beams, gt.shape[::-1])
            for name, m in band_masks(gt, sd).items():
                pair = err.setdefault(name, [[], []])
                pair[0].append(np.abs(learned[m] - gt[m]) / gt[m])
                pair[1].append(np.abs(classical[m] - gt[m]) / gt[m])
                if targets is not None:
                    counts = hit.setdefault(name, [0, 0, 0])
                    counts[0] += int(m.sum())
                    counts[1] += int((m & (sd.depth > 0)).sum())
                    counts[2] += int((m & (targets > 0)).sum())
        total = sum(len(e) for e in err["all"][0])
        for name, (a, b) in err.items():
            a, b = np.concatenate(a), np.concatenate(b)
            row = [drive.name, name, f"{100 * len(a) / total:.1f} %", f"{a.mean():.4f}", f"{b.mean():.4f}",
                   f"{a.mean() / b.mean():.3f}"]
            if name in hit:
                n, own, acc = hit[name]
                row += [f"{100 * own / max(n, 1):.2f} %", f"{100 * acc / max(n, 1):.2f} %"]
            table.append(row)
    head = ["drive", "pixels", "share", "AbsRel learned", f"AbsRel {args.method}", "ratio"]
    if params is not None:
        head += ["own beams hit", f"targets {params.window} hit"]
    print_table(table, head)


if __name__ == "__main__":
    main()
