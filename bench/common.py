"""Helpers shared by the benchmarks: where the real data is, and timing."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The real KITTI excerpt: $LIDARTOUCH_TEST_DATA or ../shared/data beside the checkout."""
    env = os.environ.get("LIDARTOUCH_TEST_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    if not (root / "kitti_raw").is_dir():
        sys.exit(f"benchmark data not found at {root} (set LIDARTOUCH_TEST_DATA)")
    return root


def real_drive_path() -> Path:
    return data_root() / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0009_sync"


def best_of(fn, repeat: int = 3) -> float:
    """Best wall time in seconds of ``repeat`` calls of fn()."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best
