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
