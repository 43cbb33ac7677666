"""Write a synthetic drive in KITTI raw or KITTI odometry layout, with its exact ground truth."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes, atomic_write_json, atomic_write_text, write_png
from geoservice.geometry.se3 import invert
from geoservice.kitti.calibration import ODOMETRY_CALIB, RAW_CAM_TO_CAM, RAW_IMU_TO_VELO, RAW_VELO_TO_CAM
from geoservice.kitti.depth_png import write_depth_png
from geoservice.kitti.formats import format_kitti_timestamp, format_poses
from geoservice.kitti.oxts import format_oxts_record
from geoservice.parallel import run_tasks
from geoservice.synth.render import lidar_directions, render_frame
from geoservice.synth.rig import FRAME_PERIOD_S, kitti_like_rig, oxts_origin, oxts_record, trajectory_for
from geoservice.synth.scene import build_street

SYNTH_DATE = "2000_01_01"
START_TIME_S = 946_728_000.0  # 2000-01-01 12:00:00 UTC
FORMAT_VERSION = 1

_LIDAR_DIRS: list[np.ndarray] = []


def _render_and_write(task: tuple) -> np.ndarray:
    frame, street, rig, paths = task
    if not _LIDAR_DIRS:
        _LIDAR_DIRS.append(lidar_directions())
    fd = render_frame(street, rig, frame, _LIDAR_DIRS[0])
    name = f"{frame:0{paths['digits']}d}"
    write_png(paths["image"] / f"{name}.png", fd.image)
    atomic_write_bytes(paths["scan"] / f"{name}.bin", fd.scan.astype(np.float32).tobytes())
    write_depth_png(paths["depth"] / f"{name}.png", fd.depth)
    write_png(paths["instances"] / f"{name}.png", fd.instances)
    return fd.T_world_imu


def drive_path(out: str | Path, layout: str = "raw", drive_id: int = 1) -> Path:
    """Where :func:`write_synthetic_drive` puts the drive folder."""
    out = Path(out)
    if layout == "raw":
        return out / SYNTH_DATE / f"{SYNTH_DATE}_drive_{drive_id:04d}_sync"
    return out / "sequences" / f"{drive_id:02d}"


def _check_arguments(frames: int, layout: str, width: int, height: int) -> None:
    if frames < 1:
        raise ValueError("frames must be at least 1")
    if layout not in ("raw", "odometry"):
        raise ValueError("layout must be 'raw' or 'odometry'")
    if width < 32 or height < 32:
        raise ValueError("image size must be at least 32 x 32")


def _frame_folders(drive: Path, layout: str) -> dict:
    """The folders of the per-frame files of a drive in ``layout`` (created), and the frame name digits."""
    if layout == "raw":
        paths = {"digits": 10, "image": drive / "image_02" / "data", "scan": drive / "velodyne_points" / "data",
                 "depth": drive / "proj_depth" / "groundtruth" / "image_02",
                 "instances": drive / "instances" / "image_02"}
    else:
        paths = {"digits": 6, "image": drive / "image_2", "scan": drive / "velodyne",
                 "depth": drive / "proj_depth" / "groundtruth" / "image_2",
                 "instances": drive / "instances" / "image_2"}
    for key in ("image", "scan", "depth", "instances"):
        paths[key].mkdir(parents=True, exist_ok=True)
    return paths


def _write_outside_drive(out: Path, final: Path, layout: str, rig, T_world_imu: np.ndarray) -> None:
    """What KITTI keeps beside the drive folder: the raw date folder's calibration, or the odometry
    ground-truth poses file."""
    if layout == "raw":
        cam, velo, imu = rig.raw_calibration_texts()
        final.parent.mkdir(parents=True, exist_ok=True)
        for name, text in ((RAW_CAM_TO_CAM, cam), (RAW_VELO_TO_CAM, velo), (RAW_IMU_TO_VELO, imu)):
            atomic_write_text(final.parent / name, text)
    else:
        final.parent.mkdir(parents=True, exist_ok=True)
        (out / "poses").mkdir(exist_ok=True)
        atomic_write_text(out / "poses" / f"{final.name}.txt", _cam0_poses_text(rig, T_world_imu))


def write_synthetic_drive(out: str | Path, frames: int, seed: int, width: int = 1242, height: int = 375,
                          lead_vehicles: int = 1, layout: str = "raw", drive_id: int = 1, workers: int | None = None,
                          overwrite: bool = False, progress: Callable[[int], None] | None = None) -> Path:
    """Render ``frames`` frames of a street for ``seed`` and write them as a KITTI drive under ``out``.

    Returns the drive folder. The drive appears whole or not at all: it is written into a staging
    folder beside it and moved into place at the end. Deterministic for a seed and size.
    """
    _check_arguments(frames, layout, width, height)
    out = Path(out)
    final = drive_path(out, layout, drive_id)
    if final.exists() and not overwrite:
        raise DataError(final, "already exists (pass overwrite to replace it)")
    rig, traj, street = synthetic_scene(seed, frames, width, height, lead_vehicles)

    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".synth-", dir=out))
    try:
        drive = stage / "drive"
        paths = _frame_folders(drive, layout)
        poses: list[np.ndarray] = []
        tasks = [(f, street, rig, paths) for f in range(frames)]
        for T in run_tasks(_render_and_write, tasks, workers or os.cpu_count() or 1):
            poses.append(T)
            if progress:
                progress(1)
        T_world_imu = np.stack(poses)
        times = START_TIME_S + np.arange(frames) * FRAME_PERIOD_S
        _write_metadata(drive, layout, rig, traj, T_world_imu, times, seed, frames, lead_vehicles, (width, height))
        _write_outside_drive(out, final, layout, rig, T_world_imu)
        if final.exists():
            shutil.rmtree(final)
        os.replace(drive, final)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return final


def synthetic_scene(seed: int, frames: int, width: int, height: int, lead_vehicles: int) -> tuple:
    """(rig, trajectory, street) of the drive :func:`write_synthetic_drive` renders for these arguments:
    what a test needs to cast its own rays into the scene (exact depth anywhere, at any time)."""
    rig = kitti_like_rig(width, height)
    rng = np.random.default_rng(seed)
    traj = trajectory_for(rig, phase=float(rng.uniform(0, 2 * np.pi)))
    length = traj.speed * frames * FRAME_PERIOD_S
    return rig, traj, build_street(seed, -60.0, length + 450.0, traj, lead_vehicles)


def _cam0_poses_text(rig, T_world_imu: np.ndarray) -> str:
    """KITTI poses of the rectified cam0, relative to the first frame."""
    T_imu_cam0 = invert(rig.T_rect0_velo @ rig.T_velo_imu)
    T_w_cam0 = T_world_imu @ T_imu_cam0
    return format_poses(invert(T_w_cam0[0]) @ T_w_cam0)


def _write_metadata(drive: Path, layout: str, rig, traj, T_world_imu: np.ndarray, times: np.ndarray,
                    seed: int, frames: int, lead_vehicles: int, size: tuple[int, int]) -> None:
    stamps = "".join(format_kitti_timestamp(t) + "\n" for t in times)
    if layout == "raw":
        origin, scale = oxts_origin(traj)
        oxts_dir = drive / "oxts" / "data"
        oxts_dir.mkdir(parents=True, exist_ok=True)
        for f, t in enumerate(times - START_TIME_S):
            record = oxts_record(traj, float(t), origin, scale)
            atomic_write_text(oxts_dir / f"{f:010d}.txt", format_oxts_record(record))
        for sub in ("image_02", "oxts", "velodyne_points"):
            atomic_write_text(drive / sub / "timestamps.txt", stamps)
        half = FRAME_PERIOD_S / 2
        atomic_write_text(drive / "velodyne_points" / "timestamps_start.txt",
                          "".join(format_kitti_timestamp(t - half) + "\n" for t in times))
        atomic_write_text(drive / "velodyne_points" / "timestamps_end.txt",
                          "".join(format_kitti_timestamp(t + half) + "\n" for t in times))
        atomic_write_text(drive / "poses.txt", _cam0_poses_text(rig, T_world_imu))
    else:
        atomic_write_text(drive / ODOMETRY_CALIB, rig.odometry_calibration_text())
        atomic_write_text(drive / "times.txt", "".join(f"{t - times[0]:.6e}\n" for t in times))
    T_imu_cam = invert(rig.T_cam2_imu)
    atomic_write_json(drive / "synth.json", {
        "format_version": FORMAT_VERSION, "generator": "lidartouch synth", "seed": seed, "frames": frames,
        "image_size": list(size), "lead_vehicles": lead_vehicles, "lead_vehicle_ids": list(range(1, lead_vehicles + 1)),
        "speed_m_s": traj.speed, "layout": layout,
        "T_world_cam": [(T @ T_imu_cam).tolist() for T in T_world_imu],
        "note": "T_world_cam: exact colour-camera poses (world = street frame). Depth PNGs: camera z, "
                "0 = sky or beyond 200 m. Instance ids: 1..K lead vehicles, >= 101 parked cars.",
    })


def synthetic_ground_truth(drive: Path) -> dict:
    """The ``synth.json`` of a synthetic drive, with ``T_world_cam`` as an (N, 4, 4) array."""
    meta = json.loads((Path(drive) / "synth.json").read_text())
    meta["T_world_cam"] = np.array(meta["T_world_cam"])
    return meta


def scene_of(drive: Path) -> tuple:
    """The (rig, trajectory, street) of a synthetic drive on disk (:func:`synthetic_scene`)."""
    meta = synthetic_ground_truth(drive)
    return synthetic_scene(meta["seed"], meta["frames"], *meta["image_size"], meta["lead_vehicles"])

