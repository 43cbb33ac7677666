"""Helpers shared by the benchmarks: where the real data is, its pose cache, and timing."""

from __future__ import annotations

import os
import statistics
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


def call_ms(fn, sync=None) -> float:
    """Milliseconds of one call of ``fn()``; ``sync``: called before and after (torch.cuda.synchronize on
    a GPU, whose work is asynchronous), none on the CPU."""
    if sync is not None:
        sync()
    t = time.perf_counter()
    fn()
    if sync is not None:
        sync()
    return 1000 * (time.perf_counter() - t)


def median_ms(fn, repeat: int, sync=None) -> float:
    """The median of ``repeat`` timed calls of ``fn()`` after one untimed (allocations, kernel choice)."""
    fn()
    return statistics.median(call_ms(fn, sync) for _ in range(repeat))


def median_ms_in_rounds(fns: dict, rounds: int = 3, block: int = 5) -> dict[str, float]:
    """Milliseconds per call of each of ``fns`` (name -> fn()), measured side by side: in each of
    ``rounds`` rounds every fn runs once to warm up, then ``block`` timed calls in a row; the median of
    the rounds' medians. The machine's speed drifts over a minute (eager fp32 235-297 ms a frame in
    one hour), so the paths are timed in the same stretch of time, not one after the other."""
    medians: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            medians[name].append(median_ms(fn, block))
    return {name: statistics.median(v) for name, v in medians.items()}


def best_of(fn, repeat: int = 3) -> float:
    """Best wall time in seconds of ``repeat`` calls of fn() (no warm-up: a first call counts)."""
    return min(call_ms(fn) for _ in range(repeat)) / 1000


def build_pose_cache(drives, path: Path, workers: int = 2) -> Path:
    """The pose cache of ``drives`` (one opened drive or a list of them) at ``path`` as the training
    configs use it: 4 beams, sources at -1 and +1."""
    from geoservice.poses.build import build_poses
    from geoservice.poses.cache import PoseCache
    from geoservice.poses.estimate import PoseBuildParams
    from geoservice.poses.plan import plan_drive

    drives = drives if isinstance(drives, (list, tuple)) else [drives]
    params = PoseBuildParams(beams=4, offsets=(-1, 1))
    with PoseCache(path, params.to_dict()) as cache:
        build_poses([plan_drive(d, params) for d in drives], cache, params, workers=workers)
    return path


def untrained(arch: str, height: int, width: int):
    """A :class:`learn.checkpoint.Checkpoint` of ``arch`` at ``height`` x ``width`` with seeded initial
    weights (speed and the agreement between inference paths need no training)."""
    import torch

    from learn.checkpoint import Checkpoint, ModelSpec
    from learn.config import load_config

    cfg = load_config(None, [f"model.arch={arch}", f"data.height={height}", f"data.width={width}"])
    spec = ModelSpec.of(cfg)
    torch.manual_seed(0)
    return Checkpoint(spec, cfg.model_dump(), spec.build().state_dict())


def untrained_checkpoint(arch: str, height: int, width: int, path: Path) -> Path:
    """:func:`untrained`, written to ``path``."""
    from learn.checkpoint import save_checkpoint

    save_checkpoint(path, untrained(arch, height, width))
    return path
