"""Accumulated 4-beam LiDAR against the 64-beam scan of the same frame, on every shared real drive:
per window and filter, the 64-beam pixels hit (vs the frame's own beams), the error of the other
frames' points, each filter's precision / recall of the wrong ones (> 10 % off), and the classical
completion of the accumulated points (AbsRel / RMSE / d1 / scale, Garg crop, no rescaling) beside the
single-frame one; with the project's own smoothed poses and, where the drive has them, its reference
poses (OXTS or KITTI ground truth).

    python bench/accumulate.py [--every 2] [--cache-dir DIR]

The pose caches are built once into ``--cache-dir`` as ``lidartouch poses build`` would."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np
from common import data_root

from api.cli.common import print_table
from geoservice.depth.accumulate import Window, move_returns, relative_to
from geoservice.depth.accumulated_depth import (
    DEFAULT_FILTERS,
    FILTERS,
    AccumulateParams,
    accumulated_returns,
    chosen_road,
    drop_masks,
)
from geoservice.depth.completion import complete
from geoservice.depth.scattered import complete_scattered, complete_standing
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.geometry.projection import pixel_indices, zbuffer
from geoservice.kitti.drive import open_drive
from geoservice.poses.drive_poses import drive_trajectory
from learn.data.ground_truth import find_ground_truth
from learn.evaluation.metrics import MetricsAccumulator, crop_mask

SPARSIFY = SparsifyParams(beams=4)
WRONG = 0.1
POINT_WINDOWS = ("2:2", "5:0", "5:5")
FILTER_SETS = {"none": (), **{f: (f,) for f in FILTERS}, "default": DEFAULT_FILTERS,
               "default + photometric": (*DEFAULT_FILTERS, "photometric")}


def point_rows(drive, frames, poses, window: Window) -> list[list]:
    """One row per filter set: coverage, error of the other frames' points, precision / recall."""
    acc = {name: {"cov": [], "err": [], "tp": 0, "drop": 0} for name in FILTER_SETS}
    wrong_total = 0
    w, h = drive.calibration.image_size
    for t in frames:
        gt, _ = find_ground_truth(drive, t, "velodyne")
        gt = np.where(crop_mask(gt.shape), gt, 0)
        fr = window.frames(t, set(drive.scan_frames) & set(poses))
        moved = move_returns(drive, t, relative_to(poses, t, fr), SPARSIFY)
        masks = drop_masks(drive, t, moved, AccumulateParams(window, FILTERS))
        cols, rows = pixel_indices(moved.uv)
        g = gt[rows, cols]
        judged = ~moved.own & (g > 0)
        wrong = judged & (np.abs(moved.z - g) > WRONG * g)
        wrong_total += int(wrong.sum())
        own_hits = ((zbuffer(moved.uv[moved.own], moved.z[moved.own].astype(np.float32), (w, h)).depth > 0)
                    & (gt > 0)).sum()
        for name, filters in FILTER_SETS.items():
            drop = np.zeros(len(moved.z), dtype=bool)
            for f in filters:
                drop |= masks[f]
            kept = ~drop
            hits = ((zbuffer(moved.uv[kept], moved.z[kept].astype(np.float32), (w, h)).depth > 0) & (gt > 0)).sum()
            a = acc[name]
            a["cov"].append(hits / max(own_hits, 1))
            a["err"].append(np.abs(moved.z - g)[judged & kept] / g[judged & kept])
            a["tp"] += int((drop & wrong).sum())
            a["drop"] += int((drop & judged).sum())
    out = []
    for name, a in acc.items():
        err = np.concatenate(a["err"]) if a["err"] else np.zeros(0)
        prec = a["tp"] / a["drop"] if a["drop"] else float("nan")
        rec = a["tp"] / wrong_total if wrong_total else float("nan")
        out.append([str(window), name, f"{np.mean(a['cov']):.2f}x", f"{100 * np.median(err):.1f}" if len(err) else "-",
                    f"{100 * np.percentile(err, 95):.1f}" if len(err) else "-",
                    f"{100 * (err > WRONG).mean():.1f}" if len(err) else "-",
                    "-" if name == "none" else f"{prec:.2f} / {rec:.2f}"])
    return out


def completion_rows(drive, frames, poses) -> list[list]:
    """AbsRel / RMSE / d1 / scale of the single-frame and the accumulated completions; beside each
    ``ground`` the same knots linear between them (``linear``) or standing on the road (``standing``)."""
    size, K = drive.calibration.image_size, drive.calibration.K
    names = ["ground, frame t alone", "rings, frame t alone", "ground standing, frame t alone"]
    for window in ("5:0", "5:5"):
        names += [f"ground, accumulated {window}", f"ground linear, accumulated {window}"]
    scores = {k: MetricsAccumulator(rescale=False) for k in names}
    chosen = {"5:0": 0, "5:5": 0}
    for t in frames:
        gt, _ = find_ground_truth(drive, t, "velodyne")
        sd, _ = frame_sparse_depth(drive, t, SPARSIFY)
        scores["ground, frame t alone"].update(complete(sd, "ground"), gt)
        scores["rings, frame t alone"].update(complete(sd, "rings"), gt)
        scores["ground standing, frame t alone"].update(complete_standing(sd.uv, sd.z, sd.rings, size, K), gt)
        for window in chosen:
            r = accumulated_returns(drive, t, poses, AccumulateParams.for_completion(Window.parse(window)),
                                    SPARSIFY).returns
            road = chosen_road(r, size, K)      # what complete_accumulated(r, size, "ground", K) stands on
            for name, on in ((f"ground, accumulated {window}", road), (f"ground linear, accumulated {window}", None)):
                scores[name].update(complete_scattered(r.uv, r.z, r.rings, r.source, r.own, size, road=on), gt)
            chosen[window] += road is not None
    rows, alone = [], scores["ground, frame t alone"].result().abs_rel
    for name, s in scores.items():
        m = s.result()
        window = name.split()[-1]
        stood = f"{chosen[window]} / {len(frames)}" if name.startswith("ground, accumulated") else ""
        rows.append([name, m.count, f"{m.abs_rel:.4f}", f"{m.abs_rel / alone:.3f}x", f"{m.rmse:.2f}", f"{m.a1:.3f}",
                     f"{m.scale_ratio_median:.3f}", stood])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", type=int, default=2, help="frame step on raw drives (default 2)")
    ap.add_argument("--cache-dir", default="/tmp/lidartouch-bench-poses", help="where the pose caches are built")
    args = ap.parse_args()
    root = data_root()
    drives = sorted((root / "kitti_raw").glob("*/*_sync")) + sorted((root / "kitti_odometry" / "sequences").glob("*"))
    for path in drives:
        drive = open_drive(path)
        frames = drive.paired_frames[::args.every] if "kitti_raw" in path.parts else drive.paired_frames
        sources = {"own smoothed": drive_trajectory(drive, "cache",
                                                    build_into=Path(args.cache_dir) / f"{path.name}.sqlite",
                                                    workers=2)}
        with contextlib.suppress(DataError):   # a drive without reference poses has its own only
            sources["reference"] = drive_trajectory(drive, "reference")
        for label, poses in sources.items():
            rows = [r for w in POINT_WINDOWS for r in point_rows(drive, frames, poses, Window.parse(w))]
            print(f"\n{drive.name}, {label} poses: the other frames' points ({len(frames)} frames)")
            print_table(rows, ["window", "filters", "64-beam px hit", "median %", "p95 %", "> 10 % off",
                               "precision / recall"])
            print(f"\n{drive.name}, {label} poses: completion")
            print_table(completion_rows(drive, frames, poses), ["completion", "frames", "AbsRel", "vs alone",
                                                                "RMSE m", "d1", "scale", "frames standing"])


if __name__ == "__main__":
    main()
