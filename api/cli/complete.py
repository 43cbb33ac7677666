"""``lidartouch complete``: dense depth PNGs of a drive from its N-beam LiDAR alone, by classical
completion (no learning): the free baseline a learned model must beat."""

from __future__ import annotations

import argparse

from api.cli.sparsify import add_job_arguments, run_job
from geoservice.depth.completion import METHODS


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Keep N beams of every scan (as sparsify does), project them, and complete them to dense depth "
                     "with no learning: 'rings' interpolates inverse depth linearly between consecutive rings in each "
                     "image column (exact for a flat road; each ring first filled along its row; constant above "
                     "the top ring and below the lowest), 'ground' the same with the ground plane (the inverse "
                     "depth of the two lowest rings) extrapolated below the lowest ring, the best measured, "
                     "'nearest' gives every pixel the depth of its nearest LiDAR pixel. Writes "
                     "DIR/<frame:010d>.png (uint16, metres x 256) and DIR/summary.json; frames already done are "
                     "skipped when run again; a broken scan fails its frame only. With --accumulate P, each frame "
                     "is completed with the filtered beams of its P frames before (causal), moved into it with the "
                     "drive's poses.")
    add_job_arguments(p)
    p.add_argument("--method", choices=METHODS, default="ground", help="completion method (default ground)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return run_job(args, "complete", args.method)
