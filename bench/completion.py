"""The free baselines: classical completion of the 4-beam input (no learning) against the 64-beam scan
of every shared real drive (Garg crop, no rescaling), as ``lidartouch evaluate`` scores a model.

    python bench/completion.py [--beams 4] [--every 5]

Raw drives: every ``--every``-th frame; odometry sequences: all their frames."""

from __future__ import annotations

import argparse
import time

from common import data_root

from api.cli.common import print_table
from geoservice.depth.completion import METHODS
from geoservice.kitti.drive import open_drive
from learn.evaluation.classical import ClassicalPredictor
from learn.evaluation.evaluate import evaluate_drive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--beams", type=int, default=4)
    ap.add_argument("--every", type=int, default=5, help="frame step on raw drives (default 5)")
    args = ap.parse_args()
    root = data_root()
    drives = sorted((root / "kitti_raw").glob("*/*_sync")) + sorted((root / "kitti_odometry" / "sequences").glob("*"))
    rows = []
    for path in drives:
        drive = open_drive(path)
        frames = drive.paired_frames
        if "kitti_raw" in path.parts:
            frames = frames[::args.every]
        for method in METHODS:
            t0 = time.perf_counter()
            m = evaluate_drive(ClassicalPredictor(method, args.beams), drive, frames, "velodyne").metric
            ms = 1000 * (time.perf_counter() - t0) / len(frames)
            rows.append([path.name, method, m.count, f"{m.abs_rel:.3f}", f"{m.rmse:.2f}", f"{m.a1:.3f}",
                         f"{m.scale_ratio_median:.3f}", f"{ms:.0f}"])
    print_table(rows, ["drive", "method", "frames", "AbsRel", "RMSE m", "d1", "scale", "ms/frame (with GT)"])


if __name__ == "__main__":
    main()
