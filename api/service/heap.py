"""Memory the service's requests freed, given back to the system (glibc).

Every request decodes an upload (a 1.4 MB image, a 1.9 MB scan) and makes maps, pyramids and
descriptors of the same sizes in one of the server's threads. glibc serves blocks over its mmap
threshold from mappings of their own, but raises the threshold to the size of every such block freed
(up to 32 MB), so from the first requests on these buffers come from the arenas, whose free space
stays resident: the server held 821 MB after 500 requests and crept on. Two things bound it without
changing how a request allocates (docs/service.md#memory):

- at most :data:`ARENAS` arenas: glibc's default, 8 per core, gives the request threads and the
  network's threads heaps of their own, each holding the free space of the requests it served;
- ``malloc_trim`` from a background thread every few seconds gives the arenas' free pages back.

Keeping every large block in its own mapping plateaus too (480 MB) but costs a third of the throughput
(a mapping and its page faults per buffer, in 4 threads at once).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading

log = logging.getLogger("lidartouch.service")

# Seconds between two trims: a trim of a ~1 GB heap takes a few milliseconds of one core.
TRIM_INTERVAL_S = 5.0
# Arenas the process's threads share once the service starts (glibc's malloc.h: M_ARENA_MAX = -8).
ARENAS = 2
M_ARENA_MAX = -8


def _libc() -> ctypes.CDLL | None:
    """The C library, None where it is not glibc (no malloc_trim: musl, macOS)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    except (OSError, AttributeError, TypeError):
        return None
    return libc


def limit_arenas(arenas: int = ARENAS) -> bool:
    """Let threads made from now on share at most ``arenas`` arenas; False without glibc."""
    libc = _libc()
    return libc is not None and libc.mallopt(M_ARENA_MAX, arenas) == 1


class HeapTrimmer:
    """A daemon thread that gives the heap's free pages back every ``interval_s`` seconds while the
    service runs (:meth:`start`, :meth:`stop`); does nothing without glibc."""

    def __init__(self, interval_s: float = TRIM_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self.trims = 0
        libc = _libc()
        self._trim = None if libc is None else libc.malloc_trim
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
