"""Keeping freed memory in the process, for loops that allocate large NumPy temporaries per item.

A sweep costs several megabytes of temporaries (the scan, its azimuths, a full-size depth map and
its 16-bit copy). glibc hands such blocks back to the system when they are freed and maps fresh,
zeroed pages for the next item, one page fault per 4 KiB: measured on the real drive, 2 ms of the
7 ms that ``lidartouch sparsify`` spends on a frame. Asking glibc to keep a pad of freed memory at
the top of its heap removes that cost; elsewhere (another C library, another OS) nothing changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

_M_TOP_PAD = -2  # glibc's mallopt parameter: bytes to keep when the heap shrinks (and to add when it grows)
TOP_PAD_BYTES = 64 * 2**20

_applied: list[bool] = []


def retain_freed_memory() -> bool:
    """Keep up to :data:`TOP_PAD_BYTES` of freed heap memory for reuse in this process (glibc only;
    once per process). True when the setting is in effect."""
    if not _applied:
        _applied.append(_set_top_pad())
    return _applied[0]


def _set_top_pad() -> bool:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_TOP_PAD, TOP_PAD_BYTES))
    except (OSError, AttributeError):
        return False
