"""What a pose build computes: the pairs of a drive, cut into chunks of consecutive targets."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from geoservice.kitti.drive import Drive
from geoservice.poses.estimate import PoseBuildParams


@dataclass(frozen=True)
class DrivePlan:
    drive: Drive
    requested: list[tuple[int, int]]
    pairs: list[tuple[int, int]]          # requested + graph-only pairs
    frames: list[int]                     # every frame of a pair


def plan_drive(drive: Drive, params: PoseBuildParams, targets: Sequence[int] | None = None) -> DrivePlan:
    """Pairs (target, target + offset) of a drive: every target whose sources all exist on disk."""
    on_disk = set(drive.frames)
    cands = sorted(on_disk if targets is None else {int(t) for t in targets} & on_disk)
    requested = [(t, t + o) for t in cands if all(t + o in on_disk for o in params.offsets)
                 for o in params.offsets]
    chosen = sorted({t for t, _ in requested})
    extra = [(t, t + o) for t in chosen for o in params.graph_offsets
             if o not in params.offsets and t + o in on_disk]
    pairs = sorted(set(requested) | set(extra))
    frames = sorted({f for p in pairs for f in p})
    return DrivePlan(drive, requested, pairs, frames)


# Targets per chunk at most (a chunk is also the unit a killed build loses), and at least while there
# are that many (frames at chunk borders are computed twice, so chunks are large).
MAX_CHUNK = 64
MIN_CHUNK = 8


def local_processes(targets: int, workers: int) -> int:
    """Worker processes for a local build of ``targets`` targets: 1 (this process, the features on
    threads) unless every worker gets more than one full chunk. A spawned worker pays its start-up
    (an interpreter importing OpenCV and GTSAM) and the frames at chunk borders are computed twice:
    on the real drive's 98 pairs, the whole command took 6.8 s with 2 processes, 5.2 s with one."""
    return workers if targets > workers * MAX_CHUNK else 1


def chunk_pairs(pairs: list[tuple[int, int]], workers: int, size: int | None = None) -> list[list[tuple[int, int]]]:
    """Split pairs into chunks of consecutive targets."""
    targets = sorted({t for t, _ in pairs})
    if not targets:
        return []
    if size is None:
        # One chunk per worker, within MIN_CHUNK..MAX_CHUNK targets.
        size = min(MAX_CHUNK, max(MIN_CHUNK, math.ceil(len(targets) / max(1, workers))))
    chunks = []
    for i in range(0, len(targets), size):
        block = set(targets[i:i + size])
        chunks.append([p for p in pairs if p[0] in block])
    return chunks
