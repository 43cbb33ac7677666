"""Entry point of the ``lidartouch`` command."""

from __future__ import annotations

import argparse
import sys
from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

from api.cli.common import CommandError
from geoservice.errors import DataError

# Sub-command modules, in the order --help lists them.
COMMANDS = ["info", "sparsify", "poses", "synth", "train", "evaluate", "predict", "serve", "demo"]


def _version() -> str:
    try:
        return version("lidartouch")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lidartouch",
        description="Metric poses, sparse depth and LiDARTouch depth networks from a camera and a few-beam "
                    "LiDAR (KITTI raw / odometry drives, or synthetic ones).",
    )
    parser.add_argument("--version", action="version", version=f"lidartouch {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        import_module(f"api.cli.{name.replace('-', '_')}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DataError, CommandError) as exc:
        print(f"lidartouch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lidartouch {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
