"""The frames of a batch at once on a CPU, each on a thread of its own, torch's threads divided among them.

On 2 cores one forward on 2 threads waits at every operator for the slower thread, so a decode or a PNG
written beside it (``predict --drive``'s loader and writer) stalls both cores; a frame on each thread,
one thread each, stalls only the frame it shares a core with: ``predict --drive`` of the shared drive
1.14-1.23x faster than the two frames as one forward (docs/benchmarks.md#predict).
:meth:`learn.deploy.inference.DepthPredictor.in_lanes` runs its batches this way.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch


def lanes_fit(backend: str, device: torch.device, compiled: bool, lanes: int) -> bool:
    """Whether a network of ``backend`` ("pytorch" / "onnxruntime") on ``device`` runs in ``lanes``
    lanes: PyTorch on the CPU, not through torch.compile (whose compiling is not to be entered from two
    threads at once), with a thread of torch's for each lane (ONNX Runtime's sessions have their threads
    fixed when they are made; a GPU runs a batch at once)."""
    return (lanes >= 2 and backend == "pytorch" and device.type == "cpu" and not compiled
            and torch.get_num_threads() >= lanes)


@contextmanager
def lane_pool(backend: str, device: torch.device, compiled: bool, lanes: int
              ) -> Iterator[ThreadPoolExecutor | None]:
    """``lanes`` threads to run forwards on, with torch's threads divided among them for the block, then
    put back (torch's count is the process's: every other forward of the process meanwhile has that
    share too); None where a network of ``backend`` on ``device`` does not run in lanes (:func:`lanes_fit`)."""
    if not lanes_fit(backend, device, compiled, lanes):
        yield None
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(threads // lanes)
    pool = ThreadPoolExecutor(lanes, "network-lane")
    try:
        yield pool
    finally:
        pool.shutdown()
        torch.set_num_threads(threads)
