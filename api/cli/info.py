"""``lidartouch info``: what a drive holds."""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from api.cli.common import print_json, progress_bar
from geoservice.errors import DataError
from geoservice.kitti.drive import open_drive


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Describe a KITTI raw drive, KITTI odometry sequence or synthetic drive: frame "
                     "counts, timestamps, OXTS, calibration summary, rings found in every scan, ground "
                     "truth present.")
    p.add_argument("--drive", required=True, help="drive folder (or a root holding exactly one drive)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--check", action="store_true",
                   help="also decode every image (slower); exit 1 when a scan or image is broken")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def drive_info(drive, quiet: bool = True, check_images: bool = False) -> dict:
    calib = drive.calibration
    rings: dict[int, int | str] = {}
    problems: list[str] = []
    with progress_bar(len(drive.scan_frames), "reading scans", quiet) as advance:
        for f in drive.scan_frames:
            try:
                scan = drive.scan(f)
                rings[f] = scan.num_rings
                if scan.dropped_nonfinite:
                    problems.append(f"{scan.path}: {scan.dropped_nonfinite} non-finite points (dropped)")
            except DataError as exc:
                rings[f] = f"error: {exc}"
                problems.append(str(exc))
            advance(1)
    if check_images:
        with progress_bar(len(drive.image_frames), "decoding images", quiet) as advance:
            for f in drive.image_frames:
                try:
                    drive.image(f)
                except DataError as exc:
                    problems.append(str(exc))
                advance(1)
    ts = drive.timestamps()
    ox = drive.oxts()
    gt_depth = sum(drive.depth_gt_path(f).exists() for f in drive.image_frames)
    gt_inst = sum(drive.instance_path(f).exists() for f in drive.image_frames)
    frames = drive.frames
    return {
        "drive": drive.name, "path": str(drive.path), "layout": drive.layout,
        "frames": len(frames), "first_frame": frames[0] if frames else None,
        "last_frame": frames[-1] if frames else None,
        "images": len(drive.image_frames), "scans": len(drive.scan_frames),
        "timestamps": None if ts is None else len(ts),
        "oxts_records": None if ox is None else len(ox),
        "calibration": calib.summary(),
        "rings_per_scan": {str(k): v for k, v in rings.items()},
        "ground_truth": {"depth_pngs": gt_depth, "instance_masks": gt_inst,
                         "poses": drive.ground_truth_poses() is not None},
        "problems": problems,
    }


def run(args: argparse.Namespace) -> int:
    drive = open_drive(args.drive)
    info = drive_info(drive, quiet=args.quiet, check_images=args.check)
    status = 1 if info["problems"] else 0
    if args.json:
        print_json(info)
        return status
    c = info["calibration"]
    counts = Counter(v for v in info["rings_per_scan"].values() if isinstance(v, int))
    broken = sum(not isinstance(v, int) for v in info["rings_per_scan"].values())
    ring_text = ", ".join(f"{r} rings in {n} scans" for r, n in sorted(counts.items())) or "no readable scan"
    if broken:
        ring_text += f"; {broken} scans unreadable"
    lines = [
        f"drive         {info['drive']} (KITTI {info['layout']})",
        f"path          {info['path']}",
        f"frames        {info['frames']} on disk (frames {info['first_frame']}..{info['last_frame']}): "
        f"{info['images']} images, {info['scans']} scans",
        f"timestamps    {info['timestamps'] if info['timestamps'] is not None else 'none'}",
        f"oxts          {info['oxts_records'] if info['oxts_records'] is not None else 'none'}",
        f"camera        fx {c['fx']:.3f} fy {c['fy']:.3f} cx {c['cx']:.3f} cy {c['cy']:.3f}, image "
        f"{'x'.join(map(str, c['image_size'])) if c['image_size'] else 'size unknown'} (rectified, P_rect[:, :3])",
        f"baseline      cam0 -> colour camera {', '.join(f'{v:+.4f}' for v in c['baseline_from_cam0_m'])} m",
        f"lidar         camera at {', '.join(f'{v:+.3f}' for v in c['camera_in_velodyne_frame_m'])} m in the "
        f"velodyne frame; IMU calibration {'yes' if c['has_imu'] else 'no'}",
        f"rings         {ring_text}",
    ]
    g = info["ground_truth"]
    lines.append(f"ground truth  depth PNGs {g['depth_pngs']}, instance masks {g['instance_masks']}, "
                 f"poses {'yes' if g['poses'] else 'no'}")
    print("\n".join(lines))
    for problem in info["problems"]:
        print(f"lidartouch info: {problem}", file=sys.stderr)
    return status
