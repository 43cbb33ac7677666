"""Shared command-line helpers: progress bars, output, error reporting."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable, Iterator

from tqdm import tqdm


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


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=1)
    sys.stdout.write("\n")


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


def parse_int_list(text: str) -> list[int]:
    """``"-1,1"`` -> [-1, 1]; CommandError on anything else."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CommandError(f"expected comma-separated integers, got {text!r}") from None
