"""``lidartouch sparsify``: N-beam sparse depth PNGs for a drive (and, shared with ``lidartouch
complete``, the job that writes them)."""

from __future__ import annotations

import argparse
import sys

from api.cli.common import CommandError, int_list, print_table, progress_bar
from geoservice.depth.sparsify import SparsifyParams
from geoservice.depth.sparsify_job import run_sparsify
from geoservice.kitti.drive import open_drive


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
    p.add_argument("--overwrite", action="store_true", help="redo every frame, even with other settings")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    return run_job(args, "sparsify")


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
    with progress_bar(len(drive.scan_frames), command, args.quiet) as advance:
        report = run_sparsify(drive, args.out, params, workers=args.workers, overwrite=args.overwrite,
                              progress=advance)
    done = report.done
    rows = [["frames written", len(done)], ["frames skipped (already done)", report.skipped],
            ["frames failed", len(report.failed)]]
    if done:
        rows += [["rings per scan", "/".join(sorted({str(e["rings"]) for e in done}))],
                 ["beams in image", "/".join(sorted({str(e["beams_in_image"]) for e in done}))],
                 ["points in image (mean)", f"{sum(e['points_in_image'] for e in done) / len(done):.0f}"]]
    print_table(rows, [command if completion is None else f"{command} ({completion})", str(args.out)])
    for e in report.done:
        if e["dropped_nonfinite"]:
            print(f"lidartouch {command}: warning: {drive.scan_path(e['frame'])}: {e['dropped_nonfinite']} "
                  "non-finite points dropped", file=sys.stderr)
    for e in report.failed:
        print(f"lidartouch {command}: frame {e['frame']} failed: {e['error']}", file=sys.stderr)
    return 1 if report.failed else 0
