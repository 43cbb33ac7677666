"""The service's heap trimmer gives freed memory back to the system (glibc's malloc_trim): blocks
freed in the middle of the heap stay resident until it runs (docs/service.md#memory)."""

from __future__ import annotations

import time

import pytest

from api.service.heap import HeapTrimmer


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2 ** 20


def test_a_trim_gives_back_the_free_pages_between_live_blocks() -> None:
    heap = HeapTrimmer(interval_s=3600)
    if not heap.available:
        pytest.skip("no glibc malloc_trim here")
    # 100 KB blocks come from the heap (under glibc's first mmap threshold, 128 KB); keeping every
    # tenth pins the heap's top, so free() alone cannot shrink it.
    blocks = [bytearray(100_000) for _ in range(2000)]
    held = _rss_mb()
    kept = blocks[::10]
    del blocks
    freed = _rss_mb()
    heap.trim()
    trimmed = _rss_mb()
    # 180 of the 200 MB freed: free() gave back almost none of it, the trim most of it.
    assert kept and heap.trims == 1
    assert held - freed < 40 and freed - trimmed > 120, (held, freed, trimmed)


def test_the_trimmer_runs_in_the_background_and_stops() -> None:
    heap = HeapTrimmer(interval_s=0.05)
    if not heap.available:
        pytest.skip("no glibc malloc_trim here")
    heap.start()
    deadline = time.monotonic() + 10
    while heap.trims < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    heap.stop()
    done = heap.trims
    time.sleep(0.2)
    assert done >= 3 and heap.trims == done
