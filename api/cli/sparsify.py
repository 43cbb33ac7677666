"""``lidartouch sparsify``: N-beam sparse depth PNGs for a drive (and, shared with ``lidartouch
complete``, the job that writes them)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from api.cli.common import CommandError, int_list, print_table, progress_bar
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams
from geoservice.depth.sparsify import SparsifyParams
from geoservice.depth.sparsify_job import Accumulation, run_sparsify
from geoservice.kitti.drive import Drive, open_drive
from geoservice.poses.drive_poses import POSE_SOURCES, drive_trajectory


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Recover the rings of every scan from the azimuth wrap, keep N beams (4 = 1 in 16, the "
                     "official ring choice) or explicit rings, project them into the rectified colour image with a "
                     "z-buffer and write DIR/<frame:010d>.png (uint16, metres x 256) and DIR/summary.json. "
                     "Frames already done are skipped when run again; a broken scan fails its frame only.")
    add_job_arguments(p)
    p.set_defaults(func=run)


def add_job_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of a per-frame depth PNG job of a drive (sparsify, complete)."""
    p.add_argument("--drive", required=True, help="drive folder")
    p.add_argument("--beams", type=int, default=4, help="beams to keep by the official choice (default 4)")
    p.add_argument("--rings", type=int_list,
                   help="explicit comma-separated ring ids to keep instead of --beams, e.g. 8,24 (0 = first in file)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--workers", type=int,
                   help="worker processes (default: one per 100 scans, at most 4 and the number of CPUs)")
    p.add_argument("--motion-compensation", action="store_true",
                   help="undo the ego motion within each sweep from OXTS (yaw and translation)")
    p.add_argument("--accumulate", metavar="P[:F]",
                   help="add the kept beams of the P frames before and F after each frame (F = 0 when left out: "
                        "causal, as a stream has them), moved into it with the drive's poses and filtered "
                        "(occlusion, disagreement with the frame's own returns, objects moving with the car)")
    p.add_argument("--pose-cache", metavar="FILE",
                   help="with --accumulate: the pose cache to read the smoothed poses from (default: build one "
                        "into OUT/poses.sqlite as poses build would)")
    p.add_argument("--poses", choices=POSE_SOURCES, default="cache",
                   help="with --accumulate: the project's own poses (cache, default) or the drive's reference "
                        "poses (KITTI ground truth, else OXTS)")
    p.add_argument("--overwrite", action="store_true", help="redo every frame, even with other settings")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    return run_job(args, "sparsify")


def accumulation_of(args: argparse.Namespace, drive: Drive, completion: str | None = None) -> Accumulation | None:
    """The window, filters and poses of ``--accumulate`` (None without it). CommandError on a bad
    window, one longer than the drive, or frames without a pose; nothing is written then."""
    if args.accumulate is None:
        if args.pose_cache is not None:
            raise CommandError("--pose-cache is read only with --accumulate")
        return None
    try:
        window = Window.parse(args.accumulate)
    except ValueError as exc:
        raise CommandError(f"--accumulate: {exc}") from None
    frames = drive.scan_frames
    if window.before + window.after + 1 > len(frames):
        raise CommandError(f"--accumulate {window}: the window of {window.before + window.after + 1} frames is "
                           f"longer than the drive ({len(frames)} scans)")
    build_into = None if args.pose_cache or args.poses == "reference" else Path(args.out) / "poses.sqlite"
    # The build reports the pose pairs it has (two per frame by default: -1 and +1).
    with progress_bar(2 * len(drive.paired_frames), "poses", args.quiet or build_into is None) as advance:
        poses = drive_trajectory(drive, args.poses, args.pose_cache, build_into, progress=advance)
    missing = [f for f in frames if f not in poses]
    if missing:
        raise CommandError(f"--accumulate: {len(missing)} frames of {drive.path} have no pose (first {missing[0]}); "
                           "rebuild the pose cache over the whole drive")
    return Accumulation(AccumulateParams.for_completion(window) if completion else AccumulateParams(window), poses)


def run_job(args: argparse.Namespace, command: str, completion: str | None = None) -> int:
    """Write the PNGs of ``args.drive`` (``completion`` None: the sparse points) and print the summary."""
    if args.beams <= 0:
        raise CommandError("--beams must be positive")
    if args.workers is not None and args.workers < 1:
        raise CommandError("--workers must be at least 1")
    rings = args.rings or None
    params = SparsifyParams(beams=None if rings else args.beams, rings=rings,
                            motion_compensation=args.motion_compensation, completion=completion)
    drive = open_drive(args.drive)
    accumulation = accumulation_of(args, drive, completion)
    with progress_bar(len(drive.scan_frames), command, args.quiet) as advance:
        report = run_sparsify(drive, args.out, params, workers=args.workers, overwrite=args.overwrite,
                              progress=advance, accumulation=accumulation)
    done = report.done
    rows = [["frames written", len(done)], ["frames skipped (already done)", report.skipped],
            ["frames failed", len(report.failed)]]
    if done:
        rows += [["rings per scan", "/".join(sorted({str(e["rings"]) for e in done}))],
                 ["beams in image", "/".join(sorted({str(e["beams_in_image"]) for e in done}))],
                 ["points in image (mean)", f"{sum(e['points_in_image'] for e in done) / len(done):.0f}"]]
    if done and accumulation is not None:
        rows += [["accumulated window", str(accumulation.params.window)],
                 ["pixels with a point (mean), alone -> accumulated",
                  f"{sum(e['pixels'] for e in done) / len(done):.0f} -> "
                  f"{sum(e['accumulated_pixels'] for e in done) / len(done):.0f}"]]
    print_table(rows, [command if completion is None else f"{command} ({completion})", str(args.out)])
    for e in report.done:
        if e["dropped_nonfinite"]:
            print(f"lidartouch {command}: warning: {drive.scan_path(e['frame'])}: {e['dropped_nonfinite']} "
                  "non-finite points dropped", file=sys.stderr)
    for e in report.failed:
        print(f"lidartouch {command}: frame {e['frame']} failed: {e['error']}", file=sys.stderr)
    return 1 if report.failed else 0
