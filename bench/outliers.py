"""Pose outliers of the wrong direction: today's length-only rejection against the whole-motion rules.

1. A synthetic drive (exact poses; 40 frames, 4 beams; pairs +-1 as the default build, and +-1 with
   +-2 in the graph as README's): its PnP poses, then the same with 5 % of the successful pairs
   replaced by poses of the right length, a direction turned by 30-180 degrees and 12-25 inliers
   (geoservice.synth.outliers), for five seeds. Per pipeline (length rule + Huber smoothing, as before
   the direction rules; the length rule + the robust pass; every rule + the robust pass, now): the worst requested
   pair after filtering and smoothing, the count above 0.5 m, how far the good pairs move from their
   poses when the outliers' measurements are absent (the outliers' own influence) and from the clean
   drive's (which also holds the true measurements the outliers replaced), and the clean drive's poses
   against the old pipeline's.
2. The shared real drive and the six odometry excerpts, both graphs: what each rule rejects and the
   robust pass drops, and the real drive's errors against OXTS, old and new, with OXTS priors, and with
   5 % injected outliers.

    python bench/outliers.py [--frames 40] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from common import data_root

from geoservice.geometry.se3 import relative, translation_error
from geoservice.kitti.drive import open_drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.evaluation import pair_errors, reference_poses, summarize
from geoservice.poses.plan import plan_drive
from geoservice.poses.rejection import reject_by_translation_median, reject_outliers
from geoservice.poses.smoothing import smooth
from geoservice.synth.outliers import direction_outliers
from geoservice.synth.writer import drive_path as drive_folder
from geoservice.synth.writer import write_synthetic_drive
from geoservice.types import PoseStatus, RelativePose

# The default build (pairs +-1) and README's (+-2 in the graph too).
GRAPHS = {"+-1": PoseBuildParams(offsets=(-1, 1)), "+-1, +-2": PoseBuildParams(offsets=(-1, 1), graph_offsets=(-2, 2))}
PARAMS = GRAPHS["+-1"]
SEEDS = (0, 1, 2, 3, 4)


def pnp_poses(drive_path: Path, cache_path: Path, params: PoseBuildParams) -> tuple[list[RelativePose], object]:
    drive = open_drive(drive_path)
    plan = plan_drive(drive, params)
    cache = PoseCache(cache_path, params.to_dict(), overwrite=True)
    build_poses([plan], cache, params)
    pnp = [p for _, p in cache.poses(drive.name, "pnp", requested_only=False)]
    cache.close()
    return pnp, plan


def old_pipeline(pnp, plan, priors=None):
    filtered = reject_by_translation_median(pnp, PARAMS.rejection)
    return filtered, smooth(plan.frames, filtered, plan.pairs, priors, replace(PARAMS.smoothing, robust_rounds=0),
                            covariances=False)


def robust_only(pnp, plan, priors=None):
    filtered = reject_by_translation_median(pnp, PARAMS.rejection)
    return filtered, smooth(plan.frames, filtered, plan.pairs, priors, PARAMS.smoothing, covariances=False)


def new_pipeline(pnp, plan, priors=None):
    filtered = reject_outliers(pnp, PARAMS.rejection, priors)
    return filtered, smooth(plan.frames, filtered, plan.pairs, priors, PARAMS.smoothing, covariances=False)


def errors(result, pairs, ref) -> dict[tuple[int, int], float]:
    return {(t, s): translation_error(result.pairs[(t, s)][0], relative(ref[t], ref[s])) for t, s in pairs}


def moved(a, b, pairs) -> float:
    """The largest translation difference (m) between two smoothing results over ``pairs``."""
    return max(float(np.linalg.norm(a.pairs[p][0][:3, 3] - b.pairs[p][0][:3, 3])) for p in pairs)


def synthetic(frames: int, keep: Path | None) -> None:
    base = keep or Path(tempfile.mkdtemp(prefix="outliers-"))
    drive_path = drive_folder(base)
    if not drive_path.exists():
        drive_path = write_synthetic_drive(base, frames=frames, seed=7, workers=2)
    head = ["graph", "seed", "injected", "pipeline", "rejected (injected)", "dropped (injected)", "worst pair m",
            "> 0.5 m", "good moved mm: vs outliers absent", "vs clean drive"]
    rows = []
    pipelines = {"old: length + Huber": old_pipeline, "length + robust pass": robust_only,
                 "new: all rules": new_pipeline}
    for graph, params in GRAPHS.items():
        pnp, plan = pnp_poses(drive_path, base / f"poses {graph}.sqlite", params)
        ref = reference_poses(plan.drive, "gt").poses
        req = plan.requested
        _, old_clean = old_pipeline(pnp, plan)
        _, new_clean = new_pipeline(pnp, plan)
        ok = sum(p.status == PoseStatus.OK for p in pnp)
        print(f"synthetic drive, graph {graph}: {frames} frames, {len(plan.pairs)} pairs ({len(req)} requested), "
              f"{ok} PnP ok, inliers median {np.median([p.inliers for p in pnp if p.T is not None]):.0f}; "
              f"without outliers the new pipeline is {1000 * moved(new_clean, old_clean, req):.3f} mm from the old "
              f"at most, its worst requested pair {max(errors(new_clean, req, ref).values()):.4f} m from exact")
        for seed in SEEDS:
            bad, injected = direction_outliers(pnp, 0.05, seed)
            absent = [p for p in pnp if (p.target, p.source) not in injected]
            good = [p for p in req if p not in injected]
            for name, run in pipelines.items():
                filtered, res = run(bad, plan)
                _, clean = run(pnp, plan)
                _, without = run(absent, plan)
                rejected = {(p.target, p.source) for p in filtered if PoseStatus(p.status).rejected}
                err = errors(res, req, ref)
                rows.append([graph, seed, len(injected), name, f"{len(rejected)} ({len(rejected & injected)})",
                             f"{len(res.dropped)} ({len(set(res.dropped) & injected)})", f"{max(err.values()):.3f}",
                             sum(e > 0.5 for e in err.values()), f"{1000 * moved(res, without, good):.2f}",
                             f"{1000 * moved(res, clean, good):.2f}"])
    print()
    print_rows(head, rows)


def print_rows(head: list[str], rows: list[list]) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=False)]
    for r in [head, ["-" * w for w in widths], *rows]:
        print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


def real(keep: Path | None) -> None:
    root = data_root()
    drives = [root / "kitti_raw/2011_09_26/2011_09_26_drive_0009_sync",
              *sorted((root / "kitti_odometry/sequences").iterdir())]
    base = keep or Path(tempfile.mkdtemp(prefix="outliers-real-"))
    head = ["graph", "drive", "pairs", "length", "direction", "consistency", "few inliers", "dropped by smoothing",
            "new vs old m (max)"]
    rows, evals = [], []
    for graph, params in GRAPHS.items():
        for d in drives:
            pnp, plan = pnp_poses(d, base / f"{d.name} {graph}.sqlite", params)
            _, old_s = old_pipeline(pnp, plan)
            new_f, new_s = new_pipeline(pnp, plan)
            count = {s: sum(p.status == s for p in new_f) for s in PoseStatus}
            rows.append([graph, plan.drive.name, len(plan.pairs), count[PoseStatus.REJECTED_BY_MEDIAN],
                         count[PoseStatus.REJECTED_BY_DIRECTION], count[PoseStatus.REJECTED_BY_CONSISTENCY],
                         count[PoseStatus.FEW_INLIERS], len(new_s.dropped),
                         f"{moved(new_s, old_s, plan.requested):.4f}"])
            priors = plan.drive.oxts_camera_poses()
            if priors is None:
                continue
            ref = {plan.drive.name: reference_poses(plan.drive, "oxts").poses}
            runs = [("old", "", old_s), ("new", "", new_s),
                    ("new", "OXTS priors", new_pipeline(pnp, plan, priors)[1])]
            for seed in SEEDS:
                bad, _ = direction_outliers(pnp, 0.05, seed)
                runs += [(name, f"5 % injected, seed {seed}", run(bad, plan)[1])
                         for name, run in (("old", old_pipeline), ("new", new_pipeline))]
            for name, what, res in runs:
                rel = [(plan.drive.name, RelativePose(t, s, res.pairs[(t, s)][0], PoseStatus.OK))
                       for t, s in plan.requested]
                evals.append((graph, name, what, summarize(*pair_errors(rel, ref))))
    print_rows(head, rows)
    print()
    print("real drive 0009, smoothed, against OXTS (requested pairs +-1):")
    print_rows(["graph", "pipeline", "poses", "usable", "median m", "p90 m", "max m", "> 0.5 m"],
               [[g, n, w, f"{s.usable}/{s.pairs}", f"{s.t_median_m:.4f}", f"{s.t_p90_m:.4f}", f"{s.t_max_m:.4f}",
                 s.t_above_threshold] for g, n, w, s in evals])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--keep", type=Path, help="keep the synthetic drive and caches here (made once)")
    args = ap.parse_args()
    synthetic(args.frames, args.keep)
    print()
    real(args.keep)


if __name__ == "__main__":
    main()
