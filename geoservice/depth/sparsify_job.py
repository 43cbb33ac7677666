"""N-beam sparse depth for every frame of a drive: one KITTI depth PNG per frame plus a summary.

The job is resumable and safe to kill: each PNG is written atomically (a temporary file renamed
into place), each finished frame is appended to a journal (``.summary.jsonl``) with the size and
CRC-32 of its PNG, and ``summary.json`` is rewritten atomically from the journal at the end. A rerun
skips a frame only when it is journalled and its PNG is whole (the journalled size and CRC-32), so
a PNG that a machine crash left empty or cut short is made again; the PNGs are therefore not synced
one by one. A broken scan fails its frame only; the others go on.
"""

from __future__ import annotations

import json
import os
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoservice import jsonio
from geoservice.allocator import retain_freed_memory
from geoservice.depth.accumulated_depth import (
    AccumulateParams,
    accumulated_map,
    accumulated_returns,
    complete_accumulated,
)
from geoservice.depth.completion import complete
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes, atomic_write_json
from geoservice.kitti.depth_png import encode_depth_png
from geoservice.kitti.drive import Drive, open_drive
from geoservice.parallel import auto_workers, run_tasks

JOURNAL = ".summary.jsonl"
SUMMARY = "summary.json"
PARAMS = "params.json"


@dataclass
class SparsifyReport:
    done: list[dict] = field(default_factory=list)
    skipped: int = 0
    failed: list[dict] = field(default_factory=list)


_WORKER: dict = {}


def _worker_state(path: str) -> dict:
    """The drive (and its OXTS poses, loaded on first use) cached per worker process."""
    if _WORKER.get("path") != path:
        retain_freed_memory()
        _WORKER.clear()
        _WORKER.update(path=path, drive=open_drive(path))
    return _WORKER


def _png_name(frame: int) -> str:
    return f"{frame:010d}.png"


@dataclass(frozen=True)
class Accumulation:
    """What an accumulating job needs besides its sparsify parameters: the window and filters, and
    T_world_cam per frame of the drive."""

    params: AccumulateParams
    poses: dict[int, np.ndarray]


def _frame_depth(drive: Drive, frame: int, params: SparsifyParams, imu: dict | None,
                 accumulation: Accumulation | None) -> tuple[np.ndarray, dict]:
    """(H, W) depth of one frame (sparse or completed, alone or accumulated) and its summary entry."""
    sd, entry = frame_sparse_depth(drive, frame, params, imu)
    if accumulation is None:
        return (sd.depth if params.completion is None else complete(sd, params.completion)), entry
    acc = accumulated_returns(drive, frame, accumulation.poses, accumulation.params, params, imu)
    size = drive.calibration.image_size
    sparse = accumulated_map(acc.returns, size)
    depth = sparse if params.completion is None else complete_accumulated(acc.returns, size, params.completion,
                                                                                   drive.calibration.K)
    entry.update(window_frames=acc.frames, other_points=acc.other_points, dropped=acc.dropped,
                 accumulated_pixels=int((sparse > 0).sum()))
    return depth, entry


def _process(task: tuple[str, int, SparsifyParams, str, Accumulation | None]) -> dict:
    """Write the PNG of one frame; its journal entry (or the reason it failed)."""
    path, frame, params, out_dir, accumulation = task
    state = _worker_state(path)
    drive = state["drive"]
    try:
        if params.motion_compensation and "poses" not in state:
            ox = drive.oxts()
            state["poses"] = None if ox is None else ox.imu_poses()
        depth, entry = _frame_depth(drive, frame, params, state.get("poses"), accumulation)
        data = encode_depth_png(depth)
        atomic_write_bytes(Path(out_dir) / _png_name(frame), data, durable=False)
        return {**entry, "png_bytes": len(data), "png_crc32": zlib.crc32(data)}
    except DataError as exc:
        return {"frame": int(frame), "error": str(exc)}


def _read_journal(out_dir: Path) -> dict[int, dict]:
    entries: dict[int, dict] = {}
    p = out_dir / JOURNAL
    if p.exists():
        for line in p.read_text().splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: that frame is simply done again
            entries[int(e["frame"])] = e
    return entries


def _is_done(entry: dict | None, png: Path) -> bool:
    """A journalled frame counts as done when its PNG is there and whole: the size and CRC-32 the
    journal recorded when it was written."""
    if entry is None or "error" in entry or "png_crc32" not in entry:
        return False
    try:
        data = png.read_bytes()
    except OSError:
        return False
    return len(data) == entry["png_bytes"] and zlib.crc32(data) == entry["png_crc32"]


def _claim_folder(out_dir: Path, wanted: dict, overwrite: bool) -> None:
    """Refuse a folder written with other settings (unless ``overwrite``, which forgets what it holds);
    record ``wanted`` in it."""
    params_path = out_dir / PARAMS
    if params_path.exists() and not overwrite:
        try:
            old = json.loads(params_path.read_text())
        except json.JSONDecodeError:
            old = None
        if old != wanted:
            raise DataError(out_dir, f"was written with other settings ({old}); use another output folder "
                                     "or overwrite")
    if overwrite:
        for p in [out_dir / JOURNAL, out_dir / SUMMARY]:
            p.unlink(missing_ok=True)
    atomic_write_json(params_path, wanted)


class _Journal:
    """The append-only record of finished frames: one JSON line each, flushed to the OS at once (a
    killed run loses none), synced when the run ends."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "a")  # noqa: SIM115 - closed by close(), after the last record

    def record(self, entry: dict) -> None:
        self.file.write(jsonio.dumps(entry) + "\n")
        self.file.flush()

    def close(self) -> None:
        os.fsync(self.file.fileno())
        self.file.close()


# Scans a worker process must have to earn its start-up (~0.4 s against ~6 ms a scan).
SCANS_PER_WORKER = 100


def run_sparsify(drive: Drive, out_dir: str | Path, params: SparsifyParams, workers: int | None = None,
                 frames: Sequence[int] | None = None, overwrite: bool = False,
                 progress: Callable[[int], None] | None = None,
                 accumulation: Accumulation | None = None) -> SparsifyReport:
    """Write ``out_dir/<frame:010d>.png`` for every scan frame and ``out_dir/summary.json``.
    ``workers``: processes (None: one per :data:`SCANS_PER_WORKER` scans to do, at most 4);
    ``accumulation``: each frame with the returns of its window's frames (None: alone)."""
    out_dir = Path(out_dir)
    wanted = {"drive": str(drive.path), **params.describe()}
    if accumulation is not None:
        wanted["accumulate"] = accumulation.params.describe()
    out_dir.mkdir(parents=True, exist_ok=True)
    _claim_folder(out_dir, wanted, overwrite)
    # Fail early, once, on what every frame needs.
    _ = drive.calibration
    frames = list(drive.scan_frames if frames is None else frames)
    if not frames:
        raise DataError(drive.path, "no scans (velodyne .bin files) found")
    journal = _read_journal(out_dir)
    report = SparsifyReport()
    todo = [f for f in frames if not _is_done(journal.get(f), out_dir / _png_name(f))]
    report.skipped = len(frames) - len(todo)
    if progress and report.skipped:
        progress(report.skipped)
    if workers is None:
        workers = auto_workers(len(todo), SCANS_PER_WORKER)
    record = _Journal(out_dir / JOURNAL)
    try:
        tasks = [(str(drive.path), f, params, str(out_dir), accumulation) for f in todo]
        for entry in run_tasks(_process, tasks, workers):
            record.record(entry)
            journal[entry["frame"]] = entry
            (report.failed if "error" in entry else report.done).append(entry)
            if progress:
                progress(1)
    finally:
        record.close()
    wanted_frames = set(frames)
    atomic_write_json(out_dir / SUMMARY, [journal[f] for f in sorted(journal) if f in wanted_frames])
    return report
