"""Is there anything for the LiDARTouch losses to teach a network beyond the classical completion?

Where the ``ground`` completion of the 4-beam input is more than 10 % off the 64-beam scan (and the
pixel has no 4-beam return), this compares the photometric error (minimum over the sources t-1, t+1,
warped with the PnP poses, as training computes it) of the completion's depth with that of the
64-beam depth put in its place. If the photometric loss could correct the completion, the true depth
would have the lower error at most of those pixels. Training samples of every shared drive but the
validation one (sequence 10), every ``--every``-th, at each resolution, with SSIM + L1 (alpha 0.85,
the paper's) and L1 alone (alpha 0: per pixel, no 3x3 window mixing neighbours' depths).

    python bench/prior_signal.py [--every 3] [--sizes 96x320,192x640]

The pose cache of the drives is built first (~1 min) unless ``--pose-cache`` gives one.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from common import build_pose_cache, data_root

from api.cli.common import print_table
from geoservice.kitti.drive import open_drive
from learn.data import DatasetConfig, DepthDataset, collate
from learn.training.objective import NO_SOURCE, PoseInputs, warped_errors

TRAIN_DRIVES = ["kitti_raw/2011_09_26/2011_09_26_drive_0009_sync"] + [f"kitti_odometry/sequences/0{s}"
                                                                      for s in range(5, 10)]
OFF = 0.1   # relative error of the completion above which a pixel counts


def signal(ds: DepthDataset, every: int, alpha: float) -> tuple[int, float, float, float]:
    """(pixels, share where the true depth has the lower error, mean error of the completion, of the truth)."""
    n = wins = 0
    err_prior = err_true = 0.0
    for i in range(0, len(ds), every):
        b = collate([ds[i]])
        gt, prior = b.gt_train, b.prior
        poses = PoseInputs(b.T, b.pose_valid)
        with torch.no_grad():
            ep = warped_errors(prior, b, poses, alpha).min(1, keepdim=True).values
            et = warped_errors(torch.where(gt > 0, gt, prior), b, poses, alpha).min(1, keepdim=True).values
        off = (gt > 0) & (b.sparse_depth == 0) & ((prior - gt).abs() > OFF * gt) & (ep < NO_SOURCE) & (et < NO_SOURCE)
        n += int(off.sum())
        wins += int((et[off] < ep[off]).sum())
        err_prior += float(ep[off].sum())
        err_true += float(et[off].sum())
    return n, wins / max(n, 1), err_prior / max(n, 1), err_true / max(n, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", type=int, default=3, help="every k-th training sample (default 3)")
    ap.add_argument("--sizes", default="96x320,192x640", help="network resolutions HxW, comma-separated")
    ap.add_argument("--pose-cache", help="pose cache of the training drives (default: built in a temporary folder)")
    args = ap.parse_args()
    root = data_root()
    drives = [open_drive(root / d) for d in TRAIN_DRIVES]
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(args.pose_cache) if args.pose_cache else build_pose_cache(drives, Path(tmp) / "poses.sqlite")
        rows = []
        for size in args.sizes.split(","):
            h, w = (int(v) for v in size.split("x"))
            cfg = DatasetConfig(height=h, width=w, flip_prob=0.0, jitter=None, prior="ground", train_gt=True)
            ds = DepthDataset(drives, cfg, pose_cache=cache, train=True)
            for alpha in (0.85, 0.0):
                n, share, ep, et = signal(ds, args.every, alpha)
                rows.append([f"{h}x{w}", f"{alpha:g}", n, f"{100 * share:.1f} %", f"{ep:.4f}", f"{et:.4f}"])
    print_table(rows, ["resolution", "SSIM alpha", f"pixels > {OFF:.0%} off", "truth has lower error",
                       "error of completion", "error of truth"])


if __name__ == "__main__":
    main()
