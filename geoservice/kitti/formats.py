"""KITTI's text formats: timestamps files and poses files (12 numbers a line, a row-major 3x4 pose)."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import read_file_bytes


def parse_kitti_timestamp(text: str) -> float:
    """Seconds since the epoch (UTC) of ``YYYY-MM-DD HH:MM:SS.fffffffff``, nanoseconds kept to ~0.1 us."""
    date_part, _, frac = text.strip().partition(".")
    base = dt.datetime.strptime(date_part, "%Y-%m-%d %H:%M:%S").replace(tzinfo=dt.UTC)
    return base.timestamp() + (float("0." + frac) if frac else 0.0)


def format_kitti_timestamp(seconds: float) -> str:
    whole = math.floor(seconds)
    nanos = round((seconds - whole) * 1e9)
    if nanos == 1_000_000_000:
        whole, nanos = whole + 1, 0
    base = dt.datetime.fromtimestamp(whole, tz=dt.UTC)
    return base.strftime("%Y-%m-%d %H:%M:%S") + f".{nanos:09d}"


def read_poses_file(path: str | Path) -> np.ndarray:
    """(N, 4, 4) float64 poses from a KITTI poses file (12 numbers per line, row-major 3x4)."""
    path = Path(path)
    try:
        text = read_file_bytes(path, "poses").decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(path, "poses file is not text") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError:
            raise DataError(path, f"line {lineno} holds a value that is not a number") from None
        if v.size != 12 or not np.all(np.isfinite(v)):
            raise DataError(path, f"line {lineno} has {v.size} values, expected 12 finite numbers")
        T = np.eye(4)
        T[:3, :] = v.reshape(3, 4)
        rows.append(T)
    if not rows:
        raise DataError(path, "poses file is empty")
    return np.stack(rows)


def format_poses(poses: np.ndarray) -> str:
    """KITTI poses text of (N, 4, 4) poses."""
    return "".join(" ".join(f"{v:.9e}" for v in T[:3, :].ravel()) + "\n" for T in poses)


def read_timestamp_lines(path: Path, parse) -> dict[int, float]:
    """{line index: parse(line)} of the non-empty lines of a timestamps file; DataError naming the bad line."""
    out = {}
    for i, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                out[i] = parse(line)
            except ValueError:
                raise DataError(path, f"line {i + 1} is not a timestamp") from None
    return out
