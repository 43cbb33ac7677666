"""Shared command-line helpers: progress bars, output, error reporting."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Iterator

from tqdm import tqdm

from geoservice import jsonio


class CommandError(Exception):
    """A one-line reason for a non-zero exit (bad arguments the parser cannot catch)."""


@contextlib.contextmanager
def progress_bar(total: int, desc: str, quiet: bool = False) -> Iterator[Callable[[int], None]]:
    """A tqdm bar on standard error (only on a terminal); yields an ``advance(n)`` function."""
    bar = tqdm(total=total, desc=desc, unit="frame", disable=quiet or not sys.stderr.isatty(), file=sys.stderr,
               dynamic_ncols=True, leave=False)
    try:
        yield bar.update
    finally:
        bar.close()


def announce(predictor, prefix: str = "") -> None:
    """What runs the network (:meth:`learn.deploy.inference.DepthPredictor.describe`) on standard error at
    start-up, and on a line of its own the warning of a model this CPU may compute wrong, if any."""
    print(f"{prefix}{predictor.describe()}", file=sys.stderr)
    warning = predictor.warning   # reads the CPU's flags: once
    if warning:
        print(warning, file=sys.stderr)


def print_json(obj) -> None:
    """Strict JSON on standard output: absent or non-finite numbers are null."""
    sys.stdout.write(jsonio.dumps(obj, indent=1) + "\n")


def print_table(rows: list[list], header: list[str], file=None) -> None:
    """A plain aligned text table."""
    file = file or sys.stdout
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for k, r in enumerate(cells):
        line = "  ".join(c.rjust(w) if k and _numeric(c) else c.ljust(w) for c, w in zip(r, widths, strict=True))
        print(line.rstrip(), file=file)
        if k == 0:
            print("  ".join("-" * w for w in widths), file=file)


def _numeric(s: str) -> bool:
    try:
        float(s.rstrip("%"))
        return True
    except ValueError:
        return False


def int_list(text: str) -> tuple[int, ...]:
    """argparse type of a comma-separated integer list: ``"-1,1"`` -> (-1, 1). On the command line
    ``--offsets -1,1`` works as well as ``--offsets=-1,1`` (see :func:`api.cli.main.join_negative_lists`)."""
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_inference_options(p: argparse.ArgumentParser) -> None:
    """--device and --precision of the commands that run a depth network."""
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 (default cpu; for a .onnx: "
                                                   "ONNX Runtime's CPU or CUDA provider)")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"], default="auto",
                   help="auto (default): channels-last + bf16 autocast where the device computes bf16 natively, "
                        "else fp32; fp32: the reference path (a .onnx computes in fp32)")
    p.add_argument("--compile", action="store_true",
                   help="run the network through torch.compile: faster frames after a slow first one (for "
                        "evaluations of hundreds of frames; figures in docs/benchmarks.md)")
