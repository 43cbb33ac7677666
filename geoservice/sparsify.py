"""N-beam sparse depth for every frame of a drive: one KITTI depth PNG per frame plus a summary.

The job is resumable and safe to kill: each PNG is written atomically, each finished frame is
appended to a journal (``.summary.jsonl``) as soon as it is done, and ``summary.json`` is rewritten
atomically from the journal at the end. A rerun skips the frames already done. A broken scan fails
its frame only; the others go on.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from geoservice.depth_png import write_depth_png
from geoservice.drive import Drive, open_drive
from geoservice.errors import DataError
from geoservice.fileio import atomic_write_json
from geoservice.lidar import motion_compensate, select_rings, sweep_motion
from geoservice.parallel import run_tasks
from geoservice.projection import sparse_depth
from geoservice.types import Calibration, Scan, SparseDepth

JOURNAL = ".summary.jsonl"
SUMMARY = "summary.json"
PARAMS = "params.json"


@dataclass(frozen=True)
class SparsifyParams:
    """Which beams to keep (``beams`` by the official choice, or explicit ``rings``) and whether to
    undo the ego motion within the sweep (needs OXTS)."""

    beams: int | None = 4
    rings: tuple[int, ...] | None = None
    motion_compensation: bool = False

    def describe(self) -> dict:
        d = asdict(self)
        d["rings"] = None if self.rings is None else list(self.rings)
        return d


def scan_sparse_depth(scan: Scan, calib: Calibration, size: tuple[int, int], beams: int | None = None,
                      rings: Sequence[int] | None = None, motion: np.ndarray | None = None
                      ) -> tuple[SparseDepth, dict]:
    """The kept beams of one scan projected into an image of ``size`` = (W, H), and their counts.

    beams / rings: as :func:`geoservice.lidar.select_rings` (neither: every point); motion: (4, 4)
    T_0_1 of :func:`geoservice.lidar.motion_compensate` to undo the ego motion within the sweep
    (None: points as measured). Counts: rings, points, points_kept, points_in_image, pixels,
    beams_in_image, dropped_nonfinite.
    """
    keep = select_rings(scan, beams, rings)
    pts = scan.points[keep]
    xyz = pts[:, :3] if motion is None else motion_compensate(pts, motion)
    sd = sparse_depth(xyz, calib.T_cam_velo, calib.K, size)
    counts = {
        "rings": int(scan.num_rings),
        "points": len(scan.points),
        "points_kept": int(keep.sum()),
        "points_in_image": int(sd.in_image),
        "pixels": len(sd.index),
        "beams_in_image": len(np.unique(scan.rings[keep][sd.index])),
        "dropped_nonfinite": int(scan.dropped_nonfinite),
    }
    return sd, counts


def frame_sparse_depth(drive: Drive, frame: int, params: SparsifyParams,
                       imu_poses: dict[int, np.ndarray] | None = None) -> tuple[SparseDepth, dict]:
    """Sparse depth of one frame and its summary entry (frame and the counts of
    :func:`scan_sparse_depth`). DataError on a broken scan or calibration."""
    calib = drive.calibration
    if calib.image_size is None:
        raise DataError(drive.path, "image size unknown: no S_rect_02 in the calibration and no image")
    scan = drive.scan(frame)
    motion = None
    if params.motion_compensation:
        if imu_poses is None or calib.T_velo_imu is None:
            raise DataError(drive.path, "motion compensation needs OXTS records and calib_imu_to_velo.txt")
        try:
            motion = sweep_motion(imu_poses, frame, calib.T_velo_imu)
        except KeyError:
            raise DataError(drive.path, f"no OXTS record for frame {frame} or its neighbours") from None
    sd, counts = scan_sparse_depth(scan, calib, calib.image_size, params.beams, params.rings, motion)
    return sd, {"frame": int(frame), **counts}


@dataclass
class SparsifyReport:
    done: list[dict] = field(default_factory=list)
    skipped: int = 0
    failed: list[dict] = field(default_factory=list)


_WORKER: dict = {}


def _worker_state(path: str) -> dict:
    """The drive (and its OXTS poses, loaded on first use) cached per worker process."""
    if _WORKER.get("path") != path:
        _WORKER.clear()
        _WORKER.update(path=path, drive=open_drive(path))
    return _WORKER


def _process(task: tuple[str, int, SparsifyParams, str]) -> dict:
    path, frame, params, out_dir = task
    state = _worker_state(path)
    drive = state["drive"]
    try:
        if params.motion_compensation and "poses" not in state:
            ox = drive.oxts()
            state["poses"] = None if ox is None else ox.imu_poses()
        sd, entry = frame_sparse_depth(drive, frame, params, state.get("poses"))
        write_depth_png(Path(out_dir) / f"{frame:010d}.png", sd.depth)
        return entry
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


def run_sparsify(drive: Drive, out_dir: str | Path, params: SparsifyParams, workers: int = 1,
                 frames: Sequence[int] | None = None, overwrite: bool = False,
                 progress: Callable[[int], None] | None = None) -> SparsifyReport:
    """Write ``out_dir/<frame:010d>.png`` for every scan frame and ``out_dir/summary.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    wanted = {"drive": str(drive.path), **params.describe()}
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
    # Fail early, once, on what every frame needs.
    _ = drive.calibration
    frames = list(drive.scan_frames if frames is None else frames)
    if not frames:
        raise DataError(drive.path, "no scans (velodyne .bin files) found")
    journal = _read_journal(out_dir)
    report = SparsifyReport()
    todo = []
    for f in frames:
        e = journal.get(f)
        if e is not None and "error" not in e and (out_dir / f"{f:010d}.png").exists() and not overwrite:
            report.skipped += 1
            if progress:
                progress(1)
        else:
            todo.append(f)
    tasks = [(str(drive.path), f, params, str(out_dir)) for f in todo]
    with open(out_dir / JOURNAL, "a") as jf:
        def record(entry: dict) -> None:
            jf.write(json.dumps(entry) + "\n")
            jf.flush()
            os.fsync(jf.fileno())
            journal[entry["frame"]] = entry
            (report.failed if "error" in entry else report.done).append(entry)
            if progress:
                progress(1)

        for entry in run_tasks(_process, tasks, workers):
            record(entry)
    wanted_frames = set(frames)
    atomic_write_json(out_dir / SUMMARY, [journal[f] for f in sorted(journal) if f in wanted_frames])
    return report
