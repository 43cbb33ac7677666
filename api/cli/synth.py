"""``lidartouch synth``: a synthetic KITTI-format drive with exact ground truth."""

from __future__ import annotations

import argparse
import os

from api.cli.common import CommandError, progress_bar
from geoservice.synth.writer import write_synthetic_drive


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Ray-cast a procedural street (textured road, facades, parked cars, poles, sky; lead vehicles "
                     "driving at the ego speed) from a KITTI-like rig: colour images, 64-beam HDL-64-like scans, "
                     "OXTS, calibration, and exact ground truth (dense depth PNGs, vehicle instance masks, camera "
                     "poses). Deterministic for a seed.")
    p.add_argument("out", help="output root; the drive goes to OUT/2000_01_01/2000_01_01_drive_NNNN_sync "
                               "(raw) or OUT/sequences/NN (odometry)")
    p.add_argument("--frames", type=int, default=50, help="number of frames (default 50, 10 Hz)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--width", type=int, default=1242, help="image width (default 1242)")
    p.add_argument("--height", type=int, default=375, help="image height (default 375)")
    p.add_argument("--lead-vehicles", type=int, default=1, help="vehicles driving ahead at the ego speed (default 1)")
    p.add_argument("--layout", choices=["raw", "odometry"], default="raw", help="KITTI layout (default raw)")
    p.add_argument("--drive-id", type=int, default=1, help="drive / sequence number (default 1)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="render processes (default: all CPUs)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing drive of that name")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.frames < 1:
        raise CommandError("--frames must be at least 1")
    if args.lead_vehicles < 0:
        raise CommandError("--lead-vehicles must not be negative")
    if args.width < 32 or args.height < 32:
        raise CommandError("--width and --height must be at least 32")
    with progress_bar(args.frames, "rendering", args.quiet) as advance:
        path = write_synthetic_drive(args.out, args.frames, args.seed, args.width, args.height, args.lead_vehicles,
                                     args.layout, args.drive_id, args.workers, args.overwrite, advance)
    print(path)
    return 0
