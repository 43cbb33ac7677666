"""Sparse depth throughput on the real drive: lidartouch against the official per-point recipe.

The official recipe, transcribed as it is written (the LiDARTouch prepare scripts): azimuth-wrap
rings, keep rings range(n - 8, -1, -16), motion-compensate every kept point on its own with a 4x4
matrix built from the OXTS motion to the next frame (yaw and translation, linear in scan time), then
project with P_rect_02 and keep the nearest point per pixel. The last frame has no next OXTS record:
the recipe fails there and saves zeros; lidartouch uses the motion from the previous frame.

Besides the computation in one process, the whole command as a user runs it
(``lidartouch sparsify --beams 4 --motion-compensation``, start-up, reading, PNG encoding, journal
and summary included) on drives of 11 and 211 frames made of the real drive's scans (symbolic links,
frame i = scan i mod 51): per frame = (t(211) - t(11)) / 200, start-up = t(11) - 11 per-frame costs,
fastest of 3 runs each. The official recipe's figure is its computation alone (no PNG written), so the
whole-command speed-up is a lower bound.

    python bench/sparsify.py            # prints two tables
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import REPO, best_of, real_drive_path

from geoservice.depth.lidar import sweep_motion
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.depth.sparsify_job import run_sparsify
from geoservice.kitti.depth_png import depth_to_uint16
from geoservice.kitti.drive import open_drive


def official_recipe(scan_path, T_cam_velo: np.ndarray, K: np.ndarray, size, motion: np.ndarray | None) -> np.ndarray:
    w, h = size
    scan = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)
    if motion is None:
        return np.zeros((h, w), np.float32)
    phi = np.degrees(np.arctan2(scan[:, 1], scan[:, 0])) % 360.0
    starts = np.nonzero(np.diff(phi) < -180.0)[0] + 1
    beams = np.split(scan, starts)
    kept = [beams[i] for i in range(len(beams) - 8, -1, -16)]
    yaw = np.arctan2(motion[1, 0], motion[0, 0])
    t = motion[:3, 3]
    pts = []
    for beam in kept:
        for p in beam:
            a = np.degrees(np.arctan2(float(p[1]), float(p[0]))) % 360.0
            s = a / 360.0
            c, sn = np.cos(s * yaw), np.sin(s * yaw)
            M = np.array([[c, -sn, 0.0, s * t[0]], [sn, c, 0.0, s * t[1]], [0.0, 0.0, 1.0, s * t[2]],
                          [0.0, 0.0, 0.0, 1.0]])
            pts.append(M @ np.array([p[0], p[1], p[2], 1.0]))
    X = np.asarray(pts, dtype=np.float32)[:, :3].astype(np.float64)
    Xc = X @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
    Xc = Xc[Xc[:, 2] > 0]
    uv = Xc @ K.T
    u, v, z = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], Xc[:, 2]
    col, row = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    col, row, z = col[ok], row[ok], z[ok]
    order = np.argsort(-z)  # far first: the nearest point of a pixel is written last
    depth = np.zeros((h, w), np.float32)
    depth[row[order], col[order]] = z[order]
    return depth


def main() -> float:
    drive = open_drive(real_drive_path())
    calib = drive.calibration
    poses = drive.oxts().imu_poses()
    frames = drive.scan_frames
    params = SparsifyParams(beams=4, motion_compensation=True)

    def motion_or_none(f):
        return sweep_motion(poses, f, calib.T_velo_imu) if f + 1 in poses else None

    motions = {f: motion_or_none(f) for f in frames}

    def run_official():
        return [official_recipe(drive.scan_path(f), calib.T_cam_velo, calib.K, calib.image_size, motions[f])
                for f in frames]

    def run_ours(mc: bool):
        p = params if mc else SparsifyParams(beams=4)
        return [frame_sparse_depth(drive, f, p, poses)[0].depth for f in frames]

    official = run_official()
    ours = run_ours(True)
    t_off = best_of(run_official, 2) / len(frames)
    t_mc = best_of(lambda: run_ours(True), 5) / len(frames)
    t_plain = best_of(lambda: run_ours(False), 5) / len(frames)

    same, max_diff = 0, 0.0
    compared = [f for f in frames if motions[f] is not None]
    for i, f in enumerate(frames):
        if motions[f] is None:
            continue
        a, b = depth_to_uint16(official[i]), depth_to_uint16(ours[i])
        same += int(np.array_equal(a, b))
        max_diff = max(max_diff, float(np.abs(official[i] - ours[i]).max()))
    last_pixels = int((ours[-1] > 0).sum())

    print(f"real drive {drive.name}: {len(frames)} scans, 4 beams, 1242x375, one process")
    print(f"{'pipeline':58s} {'ms/frame':>9s} {'frames/s':>9s} {'speed-up':>9s}")
    rows = [("official recipe, per-point motion compensation", t_off),
            ("lidartouch, vectorised motion compensation", t_mc),
            ("lidartouch, no motion compensation", t_plain)]
    for name, t in rows:
        print(f"{name:58s} {1000 * t:9.2f} {1 / t:9.1f} {t_off / t:8.1f}x")
    print(f"same output (PNG values): {same}/{len(compared)} frames identical, max |depth diff| "
          f"{max_diff * 1000:.4f} mm")
    print(f"last frame ({frames[-1]}): official recipe fails and saves zeros; lidartouch: {last_pixels} pixels "
          "(motion of the previous frame)")
    return t_off


def copy_of_drive(real: Path, root: Path, frames: int) -> Path:
    """A drive of ``frames`` frames linking to the real drive's scans and OXTS (frame i = i mod 51)."""
    drive = root / real.parent.name / real.name
    for sub in ("velodyne_points/data", "oxts/data"):
        (drive / sub).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(real.parent / name, drive.parent / name)
    n = len(list((real / "velodyne_points" / "data").glob("*.bin")))
    for f in range(frames):
        for sub, ext in (("velodyne_points/data", "bin"), ("oxts/data", "txt")):
            (drive / sub / f"{f:010d}.{ext}").symlink_to(real / sub / f"{f % n:010d}.{ext}")
    return drive


def command_seconds(drive: Path, out: Path, workers: str | None) -> float:
    """Fastest of 3 whole ``lidartouch sparsify`` runs into an empty folder."""
    args = [sys.executable, "-m", "api.cli.main", "sparsify", "--drive", str(drive), "--beams", "4",
            "--motion-compensation", "--out", str(out), "-q"] + (["--workers", workers] if workers else [])
    best = float("inf")
    for _ in range(3):
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        subprocess.run(args, check=True, capture_output=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
        best = min(best, time.perf_counter() - t0)
    return best


def whole_command_table(t_official: float) -> None:
    real = real_drive_path()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        small, large = (copy_of_drive(real, tmp / f"d{n}", n) for n in (11, 211))
        drive = open_drive(large)
        in_process = best_of(lambda: run_sparsify(drive, tmp / f"in-{time.perf_counter_ns()}",
                                                  SparsifyParams(beams=4, motion_compensation=True), workers=1), 3)
        print("\nwhole command, lidartouch sparsify --beams 4 --motion-compensation (211 and 11 frames, fastest of 3)")
        print(f"{'run':58s} {'ms/frame':>9s} {'start-up s':>11s} {'speed-up':>9s}")
        print(f"{'official recipe (computation only, no PNG written)':58s} {1000 * t_official:9.2f} {'':>11s} "
              f"{1.0:8.1f}x")
        t = in_process / 211
        print(f"{'in one process: run_sparsify (PNGs, journal, summary)':58s} {1000 * t:9.2f} {'':>11s} "
              f"{t_official / t:8.1f}x")
        for workers, label in (("1", "whole command, --workers 1"), (None, "whole command, default --workers")):
            a, b = command_seconds(large, tmp / "out", workers), command_seconds(small, tmp / "out", workers)
            per = (a - b) / 200
            print(f"{label:58s} {1000 * per:9.2f} {b - 11 * per:11.2f} {t_official / per:8.1f}x")


if __name__ == "__main__":
    whole_command_table(main())
