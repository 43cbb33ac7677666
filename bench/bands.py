"""Where a model's depth gains or loses against the classical completion of its own LiDAR input: AbsRel
of both by image band (between the top and the lowest in-image ring, above the top ring, below the
lowest) and on the pixels near a depth edge, against the 64-beam scan (Garg crop, 1e-3 < gt < 80 m,
predictions clamped to the same range, no rescaling).

    python bench/bands.py --checkpoint RUN/checkpoints/best.pt --drive ../shared/data/kitti_odometry/sequences/10 \
        [--drive ANOTHER ...] [--method ground]

A pixel is near a depth edge when the 64-beam depth, nearest-filled, varies by more than 15 % (in
log depth) within 7x7 pixels of it.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from api.cli.common import print_table
from geoservice.depth.completion import METHODS, complete, nearest_fill, ring_profiles
from geoservice.kitti.drive import open_drive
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--drive", action="append", required=True)
    ap.add_argument("--method", choices=METHODS, default="ground", help="classical completion (default ground)")
    args = ap.parse_args()
    predictor = DepthPredictor.load(args.checkpoint)
    rows = []
    for path in args.drive:
        drive = open_drive(path)
        err: dict[str, list[list[np.ndarray]]] = {}
        for f in drive.paired_frames:
            gt, _ = find_ground_truth(drive, f, "auto")
            sd = predictor.drive_lidar(drive, f, always=True)
            learned = np.clip(predictor.predict(drive.image(f), sd, drive.calibration.K), MIN_DEPTH, MAX_DEPTH)
            classical = np.clip(complete(sd, args.method), MIN_DEPTH, MAX_DEPTH)
            valid = evaluation_mask(gt)
            h, w = gt.shape
            ok = np.isfinite(sd.z) & (sd.z > 0)
            rows, _ = ring_profiles(sd.uv[ok], sd.z[ok], sd.rings[ok], w)
            top, low = rows[0], rows[-1]
            v = np.arange(h, dtype=np.float64)[:, None]
            bands = {"all": valid, "between rings": valid & (v >= top) & (v <= low),
                     "above top ring": valid & (v < top), "below lowest ring": valid & (v > low),
                     "near a depth edge": valid & near_edges(gt)}
            for name, m in bands.items():
                pair = err.setdefault(name, [[], []])
                pair[0].append(np.abs(learned[m] - gt[m]) / gt[m])
                pair[1].append(np.abs(classical[m] - gt[m]) / gt[m])
        total = sum(len(e) for e in err["all"][0])
        for name, (a, b) in err.items():
            a, b = np.concatenate(a), np.concatenate(b)
            rows.append([drive.name, name, f"{100 * len(a) / total:.1f} %", f"{a.mean():.4f}", f"{b.mean():.4f}",
                         f"{a.mean() / b.mean():.3f}"])
    print_table(rows, ["drive", "pixels", "share", "AbsRel learned", f"AbsRel {args.method}", "ratio"])


if __name__ == "__main__":
    main()
