"""Shared fixtures: the real KITTI excerpt and small synthetic drives with exact ground truth."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from geoservice.drive import open_drive
from geoservice.synth.writer import write_synthetic_drive

REPO = Path(__file__).resolve().parents[1]
REAL_DRIVE = Path("kitti_raw") / "2011_09_26" / "2011_09_26_drive_0009_sync"


def _data_root() -> Path:
    env = os.environ.get("LIDARTOUCH_TEST_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real KITTI excerpt (../shared/data or $LIDARTOUCH_TEST_DATA). Missing: skipped locally,
    a failure under CI=true (the integration tests must run there)."""
    root = _data_root()
    if not (root / REAL_DRIVE).is_dir():
        msg = f"real KITTI excerpt not found at {root} (set LIDARTOUCH_TEST_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def real_drive_path(data_root: Path) -> Path:
    return data_root / REAL_DRIVE


@pytest.fixture(scope="session")
def real_drive(real_drive_path: Path):
    return open_drive(real_drive_path)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A 6-frame synthetic drive at KITTI size with two lead vehicles, raw layout."""
    root = tmp_path_factory.mktemp("synth_raw")
    write_synthetic_drive(root, frames=6, seed=11, lead_vehicles=2, workers=2)
    return root


@pytest.fixture(scope="session")
def synth_drive(synth_root: Path):
    return open_drive(synth_root)


@pytest.fixture(scope="session")
def synth_odometry(tmp_path_factory):
    """The same drive as ``synth_drive`` written in the KITTI odometry layout."""
    root = tmp_path_factory.mktemp("synth_odo")
    write_synthetic_drive(root, frames=6, seed=11, lead_vehicles=2, layout="odometry", workers=2)
    return open_drive(root)


@pytest.fixture(scope="session")
def real_pose_cache(real_drive_path: Path, tmp_path_factory) -> Path:
    """The pose cache of the real drive: 4 beams, sources at -1 and +1 (what the training configs use)."""
    from geoservice.posebuild import PoseBuildParams, build_poses, plan_drive
    from geoservice.posecache import PoseCache

    path = tmp_path_factory.mktemp("real_poses") / "poses.sqlite"
    params = PoseBuildParams(beams=4, offsets=(-1, 1))
    with PoseCache(path, params.to_dict()) as cache:
        build_poses([plan_drive(open_drive(real_drive_path), params)], cache, params, workers=2)
    return path


@pytest.fixture(scope="session")
def trained_checkpoint(real_drive_path: Path, real_pose_cache: Path, tmp_path_factory) -> Path:
    """A LiDARTouch Monodepth2-L (PnP poses, photometric + masked 4-beam LiDAR) trained on the real
    drive for 100 steps at 96x320 (about two minutes on 2 CPU cores); its last checkpoint.

    Batches of 4 make such a short run noisy: measured at the LiDAR pixels of frames 5, 10, 25, 45,
    the median relative error was 5-8 % after 100 and 110 steps but 19-25 % after 120 (recovering
    to 7-12 % at 130), so the step count is part of what this fixture is."""
    from learn.config import load_config
    from learn.trainer import Training, build_dataset, with_resolution

    out = tmp_path_factory.mktemp("trained")
    drive = open_drive(real_drive_path)
    cfg = with_resolution(load_config(REPO / "configs" / "lidartouch_monodepth2l.yaml",
                                      ["optim.max_steps=100", "optim.lr=2e-4", "data.batch_size=4",
                                       "run.checkpoint_every=50", "data.cache_images=true"]), 96, 320)
    result = Training.create(cfg, build_dataset(cfg, [drive], real_pose_cache), out / "run").run()
    return result.last
