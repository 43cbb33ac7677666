"""``lidartouch poses build | export | eval``: the batch pose cache."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from api.cli.common import CommandError, int_list, print_json, print_table, progress_bar
from geoservice import jsonio
from geoservice.errors import DataError
from geoservice.fileio import atomic_write_text
from geoservice.geometry.se3 import invert
from geoservice.kitti.drive import open_drive
from geoservice.kitti.splits import read_split
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import SMOOTHERS, PoseBuildParams
from geoservice.poses.evaluation import CacheEvaluation, evaluate_cache
from geoservice.poses.finalise import DriveReport
from geoservice.poses.plan import plan_drive
from geoservice.poses.trajectory import chain_trajectory, format_kitti_trajectory, format_tum_trajectory
from geoservice.types import POSE_METHODS, PoseMethod


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Metric relative poses between frames: SIFT once per frame, matches with "
                     "Lowe's ratio, 3D-2D correspondences from the target's N-beam LiDAR, RANSAC PnP, "
                     "rejection of outliers (length, direction, forward-backward consistency, OXTS), "
                     "robust GTSAM smoothing, all kept in an SQLite cache.")
    psub = p.add_subparsers(dest="poses_command", metavar="ACTION", required=True)

    b = psub.add_parser("build", help="compute the poses of drives into a cache (resumable)",
                        description="Compute the relative pose T (target camera -> source camera) of every pair "
                                    "(t, t + offset) whose frames exist, for one or more drives or for the frames "
                                    "of a split file. A killed build continues where it stopped when run again; "
                                    "a cache built with other settings is refused.")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--drive", action="append", help="a drive folder (repeat for several)")
    src.add_argument("--kitti-root", help="KITTI raw root holding date/drive folders (with --split)")
    b.add_argument("--split", help="split file (Eigen 'date/drive/image_02/data/N.png' lines): its frames are "
                                   "the targets")
    b.add_argument("--cache", required=True, help="SQLite pose cache file (created if missing)")
    b.add_argument("--offsets", type=int_list, default=(-1, 1),
                   help="source offsets of the requested pairs, e.g. --offsets -1,1 (the default) or -2,-1,1,2")
    b.add_argument("--graph-offsets", type=int_list, default=(),
                   help="extra offsets computed for the pose graph only, e.g. --graph-offsets -2,2")
    b.add_argument("--beams", type=int, default=4, help="LiDAR beams kept for the 3D points (default 4)")
    b.add_argument("--smooth", choices=SMOOTHERS, default="gtsam", help="pose-graph smoothing (default gtsam)")
    b.add_argument("--oxts-priors", action="store_true",
                   help="add OXTS GPS position and roll/pitch priors to the graph")
    b.add_argument("--features", type=int, default=PoseBuildParams().features.n_features,
                   help="SIFT keypoints kept per frame, strongest first (0 = all; default %(default)s)")
    b.add_argument("--band-deg", type=band_deg, default=PoseBuildParams().features.band_deg,
                   help="SIFT only below the image row at this angle above the optical axis, where LiDAR returns "
                        "can be ('none' = the whole image; default %(default)s)")
    b.add_argument("--ratio", type=float, default=0.8, help="Lowe's ratio (default 0.8)")
    b.add_argument("--no-mutual", action="store_true", help="skip the mutual nearest-neighbour check")
    b.add_argument("--window", type=int, default=PoseBuildParams().match.window,
                   help="radius (px) searched around a keypoint for a LiDAR return (default %(default)s)")
    b.add_argument("--ransac-iterations", type=int, default=100, help="RANSAC iterations (default 100)")
    b.add_argument("--ransac-threshold", type=float, default=2.0, help="RANSAC reprojection threshold px (default 2)")
    b.add_argument("--solver", choices=["epnp", "p3p", "ap3p", "sqpnp", "iterative"], default="epnp",
                   help="minimal solver inside RANSAC (default epnp)")
    b.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all CPUs)")
    b.add_argument("--executor", choices=["local", "ray"], default="local", help="local process pool or Ray")
    b.add_argument("--ray-address", help="address of a running Ray cluster (default: start Ray locally)")
    b.add_argument("--chunk-size", type=int, help="target frames per work unit (default: one unit per worker, "
                                                   "at most 64); a killed build redoes the units in flight")
    b.add_argument("--rebuild", action="store_true", help="empty a cache built with other settings and rebuild")
    b.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    b.set_defaults(func=run_build)

    e = psub.add_parser("export", help="write the poses of a cache as JSON, KITTI or TUM",
                        description="JSON: a list of {drive, target, source, T (4x4 row-major, target camera -> "
                                    "source camera, metres), status, method, inliers, reason} (status and reason "
                                    "say which rule rejected a pose or whether smoothing dropped it). kitti / tum: "
                                    "the chained trajectory of the colour camera, relative to its first frame.")
    e.add_argument("--cache", required=True)
    e.add_argument("--format", choices=["json", "kitti", "tum"], default="json")
    e.add_argument("--method", choices=POSE_METHODS, default="smoothed",
                   help="raw PnP, after rejection, or smoothed (default smoothed)")
    e.add_argument("--drive", help="drive name (needed for kitti/tum when the cache holds several)")
    e.add_argument("--out", help="output file (default: standard output)")
    e.set_defaults(func=run_export)

    v = psub.add_parser("eval", help="errors of the cached poses against reference poses",
                        description="Per pair: translation error, rotation error and magnitude ratio against the "
                                    "reference; a table of median / p90 / max and the count above 0.5 m for raw PnP, "
                                    "filtered and smoothed poses; then every pair the rules rejected or smoothing "
                                    "dropped, with its reason and its PnP pose's error.")
    v.add_argument("--cache", required=True)
    v.add_argument("--reference", default="auto",
                   help="oxts, gt (the drive's ground-truth poses), a KITTI poses FILE.txt (cam0 poses of the "
                        "cache's one drive), or auto: gt when present, else oxts (default)")
    v.add_argument("--json", action="store_true", help="print JSON (summary and per-pair errors)")
    v.set_defaults(func=run_eval)


# --- build -----------------------------------------------------------------------------------------

def band_deg(text: str) -> float | None:
    """``--band-deg``: degrees in (-90, 90), or 'none'."""
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees or 'none', not {text!r}") from None
    if not -90.0 < value < 90.0:
        raise argparse.ArgumentTypeError(f"expected degrees in (-90, 90), not {text}")
    return value


def build_params(args: argparse.Namespace) -> PoseBuildParams:
    """The build settings of a parsed `poses build` command line."""
    if not args.offsets or 0 in args.offsets or 0 in args.graph_offsets:
        raise CommandError("--offsets must be non-zero integers, e.g. -1,1")
    if args.beams <= 0:
        raise CommandError("--beams must be positive")
    base = PoseBuildParams.from_options(args.beams, args.offsets, args.graph_offsets, args.smooth, args.oxts_priors)
    return replace(base, features=replace(base.features, n_features=args.features, band_deg=args.band_deg),
                   match=replace(base.match, ratio=args.ratio, mutual=not args.no_mutual, window=args.window),
                   pnp=replace(base.pnp, iterations=args.ransac_iterations,
                               reprojection_error=args.ransac_threshold, solver=args.solver))


def _plans(args, params: PoseBuildParams):
    if args.drive:
        if args.split:
            raise CommandError("--split goes with --kitti-root, not --drive")
        return [plan_drive(open_drive(d), params) for d in args.drive]
    if not args.split:
        raise CommandError("--kitti-root needs --split")
    root = Path(args.kitti_root)
    split = read_split(args.split)
    plans, missing = [], []
    for rel, frames in split.items():
        path = root / rel
        if not path.is_dir():
            missing.append(rel)
            continue
        plans.append(plan_drive(open_drive(path), params, frames))
    if missing:
        print(f"lidartouch poses build: warning: {len(missing)} drives of the split are not under {root} "
              f"(first: {missing[0]})", file=sys.stderr)
    if not plans:
        raise DataError(root, f"none of the {len(split)} drives of {args.split} is here")
    return plans


def run_build(args: argparse.Namespace) -> int:
    params = build_params(args)
    plans = _plans(args, params)
    cache = PoseCache(args.cache, params.to_dict(), overwrite=args.rebuild)
    total = sum(len(p.requested) for p in plans)
    with progress_bar(total, "poses", args.quiet) as advance:
        reports = build_poses(plans, cache, params, workers=args.workers, executor=args.executor,
                              ray_address=args.ray_address, progress=advance, chunk_size=args.chunk_size)
    cache.close()
    print_build_reports(reports)
    return 0


def print_build_reports(reports: list[DriveReport]) -> None:
    """The summary table of a build on standard output; failed pairs with their reasons on standard error."""
    rows = [[r.drive, r.pairs, r.ok, r.failed, r.rejected, r.dropped, r.filled, f"{r.median_t:.3f}", f"{r.seconds:.1f}"]
            for r in reports]
    print_table(rows, ["drive", "pairs", "ok", "failed", "rejected", "dropped by smoothing", "filled by smoothing",
                       "median |t| m", "time s"])
    for r in reports:
        for f in r.failures[:10]:
            print(f"lidartouch poses build: {r.drive} pair {f}", file=sys.stderr)
        if len(r.failures) > 10:
            print(f"lidartouch poses build: {r.drive}: {len(r.failures) - 10} more failed pairs", file=sys.stderr)


# --- export ------------------------------------------------------------------------------------------

def _one_drive(cache: PoseCache, name: str | None) -> str:
    names = [d.drive for d in cache.drives()]
    if name is not None:
        if name not in names:
            raise DataError(cache.path, f"holds no drive {name!r} (drives: {', '.join(names) or 'none'})")
        return name
    if len(names) != 1:
        raise CommandError(f"the cache holds {len(names)} drives; choose one with --drive ({', '.join(names[:5])})")
    return names[0]


def _trajectory(cache: PoseCache, drive: str, method: PoseMethod) -> dict[int, np.ndarray]:
    if method == "smoothed":
        traj = cache.trajectory(drive)
        if not traj:
            raise DataError(cache.path, f"{drive} has no smoothed trajectory (built with --smooth none?)")
        first = invert(traj[min(traj)])
        return {f: first @ T for f, T in traj.items()}
    poses = [p for _, p in cache.poses(drive, method, requested_only=False) if abs(p.source - p.target) == 1]
    frames = sorted({f for p in poses for f in (p.target, p.source)})
    traj, guessed = chain_trajectory(poses, frames)
    if guessed:
        print(f"lidartouch poses export: warning: {len(guessed)} frames have no usable {method} pose to their "
              f"neighbour; constant velocity used (first: frame {guessed[0]})", file=sys.stderr)
    return traj


def _export_text(cache: PoseCache, args: argparse.Namespace) -> str:
    if args.format == "json":
        rows = [{"drive": d, "target": p.target, "source": p.source, "T": p.T, "status": p.status, "method": p.method,
                 "inliers": p.inliers, "reason": p.reason} for d, p in cache.poses(args.drive, args.method)]
        return jsonio.dumps(rows, indent=1) + "\n"
    drive = _one_drive(cache, args.drive)
    traj = _trajectory(cache, drive, args.method)
    if args.format == "kitti":
        return format_kitti_trajectory(traj)
    try:
        stamps = open_drive(cache.drive(drive).path).timestamps()
    except DataError:
        stamps = None
    return format_tum_trajectory(traj, stamps)


def run_export(args: argparse.Namespace) -> int:
    with PoseCache(args.cache) as cache:
        text = _export_text(cache, args)
    if args.out:
        atomic_write_text(args.out, text)
    else:
        sys.stdout.write(text)
    return 0


# --- eval --------------------------------------------------------------------------------------------

def print_evaluation(ev: CacheEvaluation) -> None:
    """The table of :func:`geoservice.poses.evaluation.evaluate_cache`: one row per method."""
    rows = []
    for method, s in ev.summaries.items():
        if not s.usable:
            rows.append([method, f"0/{s.pairs}"] + ["-"] * 7)
            continue
        ratio = "-" if s.ratio_median is None else f"{s.ratio_median:.3f}"
        rows.append([method, f"{s.usable}/{s.pairs}", f"{s.t_median_m:.3f}", f"{s.t_p90_m:.3f}", f"{s.t_max_m:.3f}",
                     s.t_above_threshold, f"{s.r_median_deg:.3f}", f"{s.r_p90_deg:.3f}", ratio])
    threshold = next(iter(ev.summaries.values())).threshold_m
    print(f"reference: {ev.reference}")
    print_table(rows, ["method", "usable", "t med m", "t p90 m", "t max m", f"> {threshold:g} m", "rot med deg",
                       "rot p90 deg", "|t| ratio"])
    if ev.flagged:
        print(f"\npairs set aside ({len(ev.flagged)}), with their PnP pose's error against the reference:")
        print_table([[f.drive, f"{f.target}->{f.source}", f.stage, f.status,
                      "-" if f.pnp_translation_m is None else f"{f.pnp_translation_m:.3f}",
                      "-" if f.pnp_rotation_deg is None else f"{f.pnp_rotation_deg:.2f}", f.reason]
                     for f in ev.flagged],
                    ["drive", "pair", "stage", "status", "PnP t err m", "PnP rot err deg", "reason"])


def run_eval(args: argparse.Namespace) -> int:
    with PoseCache(args.cache) as cache:
        ev = evaluate_cache(cache, args.reference)
    if args.json:
        print_json(ev.as_dict())
    else:
        print_evaluation(ev)
    return 0
