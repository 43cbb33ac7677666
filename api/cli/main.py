"""Entry point of the ``lidartouch`` command.

Sub-command modules are imported when their command is chosen, not all at start-up: the geometry
commands and ``--help`` never import torch (the learning commands do, when they run).
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import re
import sys
from collections.abc import Iterable, Sequence
from importlib import import_module

from api.cli.common import CommandError
from api.version import package_version
from geoservice.errors import DataError

# Sub-commands, in the order --help lists them, with their one-line help. Each is a module
# api.cli.<name> with ``configure(parser)``, which adds its arguments and sets ``func``.
COMMANDS = {
    "info": "frames, calibration and rings per scan of a drive",
    "sparsify": "write N-beam sparse depth PNGs (KITTI format) for every scan of a drive",
    "complete": "write dense depth PNGs completed from the N-beam LiDAR alone (no learning: the baseline)",
    "poses": "build, export and evaluate a pose cache (SIFT + RANSAC PnP + GTSAM)",
    "synth": "render a synthetic drive (KITTI raw or odometry layout) with exact ground truth",
    "train": "train a depth network (Monodepth2, Monodepth2-L, S2D, NLSPN, ACMNet, SAN) from camera + few-beam LiDAR",
    "evaluate": "Eigen metrics (metric and median-rescaled) and CDR of a checkpoint on a drive",
    "predict": "depth of an image, a drive, a folder of images or a video with a trained checkpoint (KITTI depth PNGs)",
    "export": "export a checkpoint's depth network to ONNX (run by predict, evaluate and serve)",
    "serve": "run the HTTP API (depth, sparse depth, poses, pose jobs, health, metrics)",
    "demo": "run the whole pipeline on a synthetic drive it renders itself",
}

# A comma-separated list that starts with a negative number ("-1,1"). argparse reads such a value as
# an unknown option; no option of ours starts with a digit, so it is always a value.
_NEGATIVE_LIST = re.compile(r"-\d[^,]*,.*")

# Commands that have written and closed every output when they return, and leave no worker process,
# event writer or open cache for an exit handler to finish: they leave without the interpreter's
# teardown of torch's modules (0.16-0.25 s of predict's start-up on 2 cores, docs/benchmarks.md#predict).
QUICK_EXIT = frozenset({"predict"})


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The ``lidartouch`` parser. Only the sub-commands in ``commands`` (default: all) get their
    arguments, which imports their modules; the others are listed by ``--help`` only."""
    parser = argparse.ArgumentParser(
        prog="lidartouch",
        description="Metric poses, sparse depth and LiDARTouch depth networks from a camera and a few-beam "
                    "LiDAR (KITTI raw / odometry drives, or synthetic ones).",
    )
    parser.add_argument("--version", action="version", version=f"lidartouch {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = set(COMMANDS) if commands is None else set(commands)
    for name, summary in COMMANDS.items():
        p = sub.add_parser(name, help=summary, description=summary)
        if name in chosen:
            import_module(f"api.cli.{name}").configure(p)
    return parser


def chosen_command(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv``: its first word that is not an option (the top-level
    options take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def join_negative_lists(argv: Sequence[str]) -> list[str]:
    """``--offsets -1,1`` as ``--offsets=-1,1``, which argparse understands."""
    out: list[str] = []
    for arg in argv:
        if out and _NEGATIVE_LIST.fullmatch(arg) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse a command line (without the program name) as ``lidartouch`` does."""
    command = chosen_command(argv)
    parser = build_parser([command] if command in COMMANDS else [])
    return parser.parse_args(join_negative_lists(argv))


def main(argv: list[str] | None = None) -> int:
    return run_command(parse_args(sys.argv[1:] if argv is None else argv))


def run_command(args: argparse.Namespace) -> int:
    """Run a parsed command line: its exit code, 2 with a one-line error for bad input."""
    try:
        return int(args.func(args) or 0)
    except (DataError, CommandError) as exc:
        print(f"lidartouch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lidartouch {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``lidartouch`` command: :func:`main`, with the command's imports made without the cyclic
    collector (its full passes over the objects torch's import makes free nothing: 0.17 of predict's
    0.85 s of imports on 2 cores, docs/benchmarks.md#predict), which are then frozen out of its way (not
    collected: the few thousand cycles of the imports stay for the process's life); then an exit that
    skips the interpreter's last collection of every object (a quarter of a second once torch is
    imported; finalisers and atexit handlers still run); a command of :data:`QUICK_EXIT` skips the whole
    teardown once its output is flushed."""
    gc.disable()
    try:
        args = parse_args(sys.argv[1:])
    finally:
        gc.freeze()
        gc.enable()
    code = run_command(args)
    if sys.argv[1:2] and sys.argv[1] in QUICK_EXIT:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    entry()
