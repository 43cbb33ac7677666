"""Helpers shared by the benchmarks: where the real data is, its pose cache, and timing."""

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


def build_pose_cache(drives, path: Path, workers: int = 2) -> Path:
    """The pose cache of ``drives`` (one opened drive or a list of them) at ``path`` as the training
    configs use it: 4 beams, sources at -1 and +1."""
    from geoservice.posebuild import PoseBuildParams, build_poses, plan_drive
    from geoservice.posecache import PoseCache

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
