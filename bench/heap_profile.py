"""Where the service's memory goes over a soak: the heap by request count.

Serves an untrained network (--model ARCH@HxW) in this process with tracemalloc on, sends N requests
(depth and pose alternating, as ``bench/load.py --soak``) from --clients threads, and prints at every
--every requests: the process's resident memory, what Python and NumPy hold (tracemalloc), glibc's
view of the C heap (``mallinfo2``: bytes in use, free inside the arenas, in mappings of their own) and
the rest (libraries, thread stacks, PyTorch's own pools). Then the sources whose allocations grew most
between the first mark and the last.

    python bench/heap_profile.py --model monodepth2l@96x320 --requests 3000 --clients 4
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import itertools
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import httpx
from common import untrained_checkpoint
from load import _send, endpoints, inputs

from api.cli.common import print_table
from api.client.in_process import serve_in_background
from api.service.settings import Settings

MB = 2 ** 20


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _mallinfo2():
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c")).mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _Mallinfo2
    return fn


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def mark(done: int, info) -> list:
    traced, _ = tracemalloc.get_traced_memory()
    rss = rss_mb()
    row = [done, f"{rss:.0f}", f"{traced / MB:.0f}"]
    if info is not None:
        m = info()
        row += [f"{m.uordblks / MB:.0f}", f"{m.fordblks / MB:.0f}", f"{m.hblkhd / MB:.0f}",
                f"{rss - (m.uordblks + m.fordblks + m.hblkhd) / MB:.0f}"]
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="monodepth2l@96x320", help="ARCH@HxW: an untrained network (%(default)s)")
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--every", type=int, default=500, help="a mark every N requests (default %(default)s)")
    ap.add_argument("--depth", type=int, default=4, help="frames kept per allocation (default %(default)s)")
    ap.add_argument("--top", type=int, default=12, help="sources of growth to list (default %(default)s)")
    args = ap.parse_args()
    files = inputs()
    info = _mallinfo2()
    rows, snaps = [], []
    lock, counter, done = threading.Lock(), itertools.count(), [0]
    with tempfile.TemporaryDirectory() as tmp:
        arch, size = args.model.split("@")
        h, w = (int(v) for v in size.split("x"))
        checkpoint = untrained_checkpoint(arch, h, w, Path(tmp) / "model.pt")
        tracemalloc.start(args.depth)
        settings = Settings(checkpoint=checkpoint)     # as bench/load.py starts it: no pose cache, no jobs
        with serve_in_background(settings) as url:
            eps = endpoints(files, with_depth=True)[:2]     # depth, pose

            def loop() -> None:
                with httpx.Client(base_url=url, timeout=300) as c:
                    while (i := next(counter)) < args.requests:
                        code, *_ = _send(c, eps[i % 2])
                        with lock:
                            done[0] += 1
                            if code != 200:
                                print(f"request {done[0]}: status {code}", flush=True)
                            if done[0] % args.every == 0:
                                rows.append(mark(done[0], info))
                                print(*rows[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
                                if len(snaps) < 2:
                                    snaps.append(tracemalloc.take_snapshot())
                                else:
                                    snaps[-1] = tracemalloc.take_snapshot()

            t0 = time.perf_counter()
            threads = [threading.Thread(target=loop) for _ in range(args.clients)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
    print_table(rows, ["requests", "RSS MB", "Python+NumPy MB", "C heap in use MB", "free in arenas MB",
                       "own mappings MB", "rest MB"])
    if len(snaps) >= 2:
        growth = snaps[-1].compare_to(snaps[0], "traceback")[:args.top]
        print(f"largest growth of Python/NumPy allocations from request {args.every} to {done[0]}:")
        for stat in growth:
            frames = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in stat.traceback[:4])
            print(f"  {stat.size_diff / MB:+8.2f} MB  {stat.count_diff:+7d} blocks  {frames}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
