"""Running independent tasks on a pool of worker processes, safely.

Workers are fresh interpreters ("spawn"): forking a process whose OpenCV thread pool has run can
deadlock the children. Spawned workers import the main module again, which is impossible when it
is not a file (``python -``, some embedded interpreters); then, and for one worker, the tasks run in
this process.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed


def _spawn_possible() -> bool:
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    return path is None or os.path.exists(path)


def auto_workers(tasks: int, per_worker: int, most: int = 4) -> int:
    """Worker processes for ``tasks`` tasks: one per ``per_worker`` tasks (a spawned worker costs its
    interpreter's start-up, which small jobs do not earn back), at most ``most`` and the CPU count."""
    return max(1, min(most, os.cpu_count() or 1, tasks // per_worker))


def run_tasks(fn: Callable, tasks: Iterable, workers: int, ordered: bool = True) -> Iterator:
    """Yield fn(task) for every task: in task order, or as they finish when not ``ordered``."""
    tasks = list(tasks)
    if workers <= 1 or len(tasks) <= 1 or not _spawn_possible():
        for t in tasks:
            yield fn(t)
        return
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=multiprocessing.get_context("spawn")) as ex:
        if ordered:
            yield from ex.map(fn, tasks)
        else:
            for fut in as_completed([ex.submit(fn, t) for t in tasks]):
                yield fut.result()
