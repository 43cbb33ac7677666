"""The service's heap trimmer gives freed memory back to the system (glibc's malloc_trim): blocks
freed in the middle of the heap stay resident until it runs (docs/service.md#memory)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from api.service.heap import ARENAS, HeapTrimmer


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


# Threads that allocate at once, then the number of arenas glibc's malloc_info reports; "service": after
# the service's state is opened, as `lidartouch serve` opens it.
_ARENAS_AFTER_THREADS = """
import ctypes, ctypes.util, sys, tempfile, threading
if sys.argv[1] == "service":
    from api.service.settings import Settings
    from api.service.state import ServiceState
    ServiceState.open(Settings())
barrier = threading.Barrier(8)
def work():
    barrier.wait()
    blocks = [bytearray(50_000) for _ in range(50)]
    barrier.wait()
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.fopen.restype = ctypes.c_void_p
libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
libc.fclose.argtypes = [ctypes.c_void_p]
with tempfile.NamedTemporaryFile(suffix=".xml") as f:
    stream = libc.fopen(f.name.encode(), b"w")
    libc.malloc_info(0, stream)
    libc.fclose(stream)
    print(open(f.name).read().count("<heap nr="))
"""


def test_the_service_shares_at_most_two_arenas_between_its_threads() -> None:
    if not HeapTrimmer().available:
        pytest.skip("no glibc here")

    def arenas(mode: str) -> int:
        run = subprocess.run([sys.executable, "-c", _ARENAS_AFTER_THREADS, mode], capture_output=True, text=True,
                             timeout=120)
        assert run.returncode == 0, run.stderr
        return int(run.stdout)

    # glibc's default gives 8 threads allocating at once arenas of their own (up to 8 per core).
    assert arenas("default") > ARENAS
    assert arenas("service") <= ARENAS
