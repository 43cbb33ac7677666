"""Relative poses on the real drive: lidartouch against the official recipe; GTSAM at scale.

1. Real drive, 4 beams, offsets +-1 (98 pairs, targets with both neighbours), reference = OXTS.
   The official recipe, transcribed: SIFT(1000) recomputed on both images of every pair,
   brute-force kNN with Lowe's ratio 0.8, keypoints truncated to int, target depth dilated 4x4,
   back-projection with K, solvePnPRansac (100 iterations, 2 px, EPnP), success also needs
   |t| > 0.15 m. Against lidartouch (SIFT once per frame, sub-pixel keypoints, nearest return,
   mutual check, LM refinement; then the rejection rules and GTSAM smoothing) with its default
   settings, in process and as the whole `lidartouch poses build` command (start-up included).
2. GTSAM smoothing of a 4,541-pose trajectory (KITTI odometry 00 ground truth) from +-1 and +-2
   relative poses with noise added.

    python bench/poses.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from common import data_root, real_drive_path

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.geometry.se3 import invert, make_T, so3_exp
from geoservice.kitti.drive import open_drive
from geoservice.kitti.formats import read_poses_file
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.evaluation import ErrorSummary, pair_errors, reference_poses, summarize
from geoservice.poses.plan import plan_drive
from geoservice.poses.smoothing import smooth
from geoservice.types import POSE_METHODS, PoseStatus, RelativePose

ROUNDS = 3


def official_pair(drive, t: int, s: int, depth_t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """The official recipe for one pair: T target->source, or None on failure."""
    img_t = cv2.imread(str(drive.image_path(t)), cv2.IMREAD_GRAYSCALE)
    img_s = cv2.imread(str(drive.image_path(s)), cv2.IMREAD_GRAYSCALE)
    sift = cv2.SIFT_create(1000)
    kp_t, des_t = sift.detectAndCompute(img_t, None)
    kp_s, des_s = sift.detectAndCompute(img_s, None)
    matches = cv2.BFMatcher().knnMatch(des_t, des_s, k=2)
    good = [m for m, n in (x for x in matches if len(x) == 2) if m.distance < 0.8 * n.distance]
    dil = cv2.dilate(depth_t, np.ones((4, 4), np.uint8))
    obj, img = [], []
    for m in good:
        u, v = (int(c) for c in kp_t[m.queryIdx].pt)
        z = dil[v, u]
        if z > 0:
            obj.append(np.linalg.inv(K) @ np.array([u, v, 1.0]) * z)
            img.append([int(c) for c in kp_s[m.trainIdx].pt])
    if len(obj) < 4:
        return None
    obj, img = np.array(obj, np.float64), np.array(img, np.float64)
    flags = cv2.SOLVEPNP_P3P if len(obj) == 4 else cv2.SOLVEPNP_EPNP
    ok, rvec, tvec, _ = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=100, reprojectionError=2.0,
                                           flags=flags)
    if not ok or np.linalg.norm(tvec) <= 0.15 or not np.all(np.isfinite(tvec)):
        return None
    return make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())


def fmt_row(name: str, s: ErrorSummary) -> str:
    return (f"{name:34s} {s.usable:3d}/{s.pairs:<3d} {s.t_median_m:8.3f} {s.t_p90_m:7.3f} "
            f"{s.t_max_m:8.3f} {s.t_above_threshold:5d} {s.r_median_deg:8.3f}")


def real_drive_table() -> None:
    drive = open_drive(real_drive_path())
    K = drive.calibration.K
    params = PoseBuildParams()
    plan = plan_drive(drive, params)
    reference = {drive.name: reference_poses(drive, "oxts").poses}
    depth = {t: frame_sparse_depth(drive, t, SparsifyParams(beams=4))[0].depth for t in {p[0] for p in plan.requested}}

    # Other load on the machine slows whichever recipe runs at that moment: the recipes take turns,
    # ROUNDS times, and each keeps its fastest round.
    official_times, timings = [], {"in process": [], "command": []}
    command = [str(Path(sys.executable).parent / "lidartouch"), "poses", "build", "--drive", str(drive.path), "-q"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(ROUNDS):
            t0 = time.perf_counter()
            official = []
            for t, s in plan.requested:
                T = official_pair(drive, t, s, depth[t], K)
                status = PoseStatus.OK if T is not None else PoseStatus.RANSAC_FAILED
                official.append((drive.name, RelativePose(t, s, T, status)))
            official_times.append((time.perf_counter() - t0) / len(plan.requested))
            cache = PoseCache(Path(tmp) / f"c{rnd}.sqlite", params.to_dict())
            t0 = time.perf_counter()
            build_poses([plan], cache, params, workers=os.cpu_count() or 1)
            timings["in process"].append((time.perf_counter() - t0) / len(plan.requested))
            if rnd == 0:
                rows.append(fmt_row("official recipe (P_rect_02)", summarize(*pair_errors(official, reference))))
                for method in POSE_METHODS:
                    rows.append(fmt_row(f"lidartouch {method}",
                                        summarize(*pair_errors(cache.poses(drive.name, method), reference))))
            cache.close()
            t0 = time.perf_counter()
            subprocess.run([*command, "--cache", str(Path(tmp) / f"cmd{rnd}.sqlite")], check=True,
                           stdout=subprocess.DEVNULL)
            timings["command"].append((time.perf_counter() - t0) / len(plan.requested))
    t_official = min(official_times)
    # The speed-up within each round too: the recipes of one round ran minutes apart at most, so a slower
    # spell of the machine moves both; the spread says how far to trust the fastest-round figures.
    per_round = {w: sorted(o / t for o, t in zip(official_times, v, strict=True)) for w, v in timings.items()}
    timings = {w: min(v) for w, v in timings.items()}
    print(f"real drive {drive.name}: {len(plan.requested)} pairs (offsets -1,+1), 4 beams, reference OXTS")
    print(f"{'recipe':34s} {'usable':7s} {'t med m':>8s} {'p90':>7s} {'max':>8s} {'>0.5m':>5s} {'rot deg':>8s}")
    print("\n".join(rows))
    print(f"\ntime per pair (fastest of {ROUNDS} alternating rounds; each round: official, then lidartouch):")
    print(f"{'recipe':48s} {'ms/pair':>8s} {'speed-up':>8s}")
    print(f"{'official (SIFT(1000) twice per pair, 1 process)':48s} {1000 * t_official:8.0f} {1.0:8.1f}")
    for key, label in (("in process", "lidartouch build_poses, in process"),
                       ("command", "lidartouch poses build, whole command")):
        spread = " / ".join(f"{r:.1f}" for r in per_round[key])
        print(f"{label:48s} {1000 * timings[key]:8.0f} {t_official / timings[key]:8.1f}   per round {spread}")
    print(f"(build = features, matching, PnP, rejection, GTSAM smoothing with covariances, cache writes, default "
          f"settings ({os.cpu_count()} workers); the whole command adds the interpreter's start-up and imports; "
          "the official recipe's time leaves out its depth maps, made beforehand)")


def gtsam_table() -> None:
    gt = read_poses_file(data_root() / "kitti_odometry_poses" / "00.txt")
    n = len(gt)
    rng = np.random.default_rng(0)
    sig_t, sig_r = 0.02, np.radians(0.1)
    cov = np.diag([sig_r ** 2] * 3 + [sig_t ** 2] * 3)
    meas = []
    for o in (1, 2):
        for t in range(n - o):
            for a, b in ((t, t + o), (t + o, t)):
                T = invert(gt[b]) @ gt[a]
                noise = make_T(so3_exp(rng.normal(0, sig_r, 3)), rng.normal(0, sig_t, 3))
                meas.append(RelativePose(a, b, T @ noise, PoseStatus.OK, covariance=cov))
    wanted = [(t, t + 1) for t in range(n - 1)]
    t0 = time.perf_counter()
    res = smooth(list(range(n)), meas, wanted, covariances=False)
    dt = time.perf_counter() - t0
    raw = [m for m in meas if m.source == m.target + 1]
    err_raw = np.median([np.linalg.norm(m.T[:3, 3] - (invert(gt[m.source]) @ gt[m.target])[:3, 3]) for m in raw])
    err_sm = np.median([np.linalg.norm(res.pairs[(t, t + 1)][0][:3, 3] - (invert(gt[t + 1]) @ gt[t])[:3, 3])
                        for t in range(n - 1)])
    t0 = time.perf_counter()
    smooth(list(range(n)), meas, wanted[:200], covariances=True)
    dt_cov = time.perf_counter() - t0
    print(f"\nGTSAM: {n} poses, {len(meas)} between factors (+-1, +-2, both directions), noise {sig_t * 100:.0f} cm "
          f"/ {np.degrees(sig_r):.2f} deg")
    print(f"smoothing time {dt:.2f} s (goal < 2 s); with marginal covariances of 200 pairs {dt_cov:.2f} s")
    print(f"median +1 translation error: raw {1000 * err_raw:.1f} mm, smoothed {1000 * err_sm:.1f} mm")


if __name__ == "__main__":
    real_drive_table()
    gtsam_table()
