"""Memory the service's requests freed, given back to the system every few seconds (glibc).

Every request decodes an upload (a 1.4 MB image, a 1.9 MB scan) and makes maps, pyramids and
descriptors of the same sizes in one of the server's threads. glibc serves blocks over its mmap
threshold from mappings of their own, but raises the threshold to the size of every such block freed
(up to 32 MB), so from the first requests on these buffers come from the threads' arenas, whose free
space stays resident: the server held 821 MB after 500 requests and crept on. Keeping every large
block in its own mapping plateaus at 480 MB but costs a third of the throughput (a mapping and its
page faults per buffer, in 4 threads at once); ``malloc_trim`` from a background thread every few
seconds gives the arenas' free pages back without changing how requests allocate
(docs/service.md#memory).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading
from collections.abc import Callable

log = logging.getLogger("lidartouch.service")

# Seconds between two trims: a trim of a ~1 GB heap takes a few milliseconds of one core.
TRIM_INTERVAL_S = 5.0


def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, None where the C library has none (musl, macOS)."""
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


class HeapTrimmer:
    """A daemon thread that gives the heap's free pages back every ``interval_s`` seconds while the
    service runs (:meth:`start`, :meth:`stop`); does nothing without glibc."""

    def __init__(self, interval_s: float = TRIM_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self.trims = 0
        self._trim = _malloc_trim()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def available(self) -> bool:
        return self._trim is not None

    def start(self) -> None:
        if self._trim is None:
            log.info("no malloc_trim in this C library: the resident memory may grow with the request count")
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="heap-trim", daemon=True)
        self._thread.start()

    def trim(self) -> None:
        """Give the free pages back now."""
        if self._trim is not None:
            self._trim(0)
            self.trims += 1

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.trim()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
