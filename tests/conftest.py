"""Shared fixtures: the real KITTI excerpt, synthetic drives with exact ground truth, pose caches and
small trained checkpoints, each made once per test session and shared by every test that asks for
the same one (they are read-only for the tests: a test that damages a drive copies it first)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from geoservice.kitti.drive import open_drive
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.synth.writer import synthetic_ground_truth, write_synthetic_drive

REPO = Path(__file__).resolve().parents[1]
REAL_DRIVE = Path("kitti_raw") / "2011_09_26" / "2011_09_26_drive_0009_sync"


def pytest_collection_modifyitems(config, items) -> None:
    """The learning-path checks first: each trains the session's small checkpoint of its network
    (``trained``), so that its time counts against that test, not against the first test to use it."""
    first = [i for i in items if i.originalname == "test_each_network_overfits_one_real_frame"]
    items[:] = first + [i for i in items if i not in first]


def _data_root() -> Path:
    env = os.environ.get("LIDARTOUCH_TEST_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def content_key(**params) -> str:
    """A short hash of ``params`` (JSON, sorted keys): the name a session artefact is kept under."""
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:16]


def lidartouch_command() -> str:
    """The installed ``lidartouch`` console script (beside this interpreter when it is not on PATH)."""
    return shutil.which("lidartouch") or os.path.join(os.path.dirname(sys.executable), "lidartouch")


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
def real_excerpt(real_drive_path: Path, tmp_path_factory) -> Callable[[int], Path]:
    """``real_excerpt(n)``: a data root holding ``kitti_raw/2011_09_26/2011_09_26_drive_0009_sync`` (the
    real drive's own path) with its first ``n`` frames only, copied (a service refuses links out of its
    data root): what a service's pose job or fuzzing may build poses of in a second, not a minute."""
    base = tmp_path_factory.mktemp("excerpts")

    @functools.cache
    def make(n: int) -> Path:
        src_date = real_drive_path.parent
        root = base / f"first_{n}"
        drive = root / src_date.relative_to(src_date.parents[1]) / real_drive_path.name
        drive.mkdir(parents=True)
        for calib in src_date.glob("calib_*.txt"):
            shutil.copy(calib, drive.parent)
        for src in real_drive_path.rglob("*"):
            rel = src.relative_to(real_drive_path)
            if src.is_file() and (rel.parent.name != "data" or int(src.stem) < n):
                (drive / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, drive / rel)
        return root

    return make


# --- synthetic drives and pose caches, once per session -------------------------------------------

@pytest.fixture(scope="session")
def synthetic_drive(tmp_path_factory) -> Callable[..., Path]:
    """``synthetic_drive(frames=..., seed=..., **options)``: the drive folder of
    :func:`geoservice.synth.writer.write_synthetic_drive` with these arguments, rendered the first
    time they are asked for in the session and shared afterwards."""
    base = tmp_path_factory.mktemp("synthetic")

    @functools.cache
    def render(frames: int, seed: int, width: int, height: int, lead_vehicles: int, layout: str,
               drive_id: int) -> Path:
        args = {"frames": frames, "seed": seed, "width": width, "height": height, "lead_vehicles": lead_vehicles,
                "layout": layout, "drive_id": drive_id}
        return write_synthetic_drive(base / content_key(**args), workers=2, **args)

    def make(frames: int, seed: int, width: int = 1242, height: int = 375, lead_vehicles: int = 1,
             layout: str = "raw", drive_id: int = 1) -> Path:
        # One cache key per drive, whether a default is passed or left out.
        return render(frames, seed, width, height, lead_vehicles, layout, drive_id)

    return make


@pytest.fixture(scope="session")
def pose_cache_of(tmp_path_factory) -> Callable[..., Path]:
    """``pose_cache_of(drive, **PoseBuildParams fields)``: the pose cache of a drive built with those
    parameters (the defaults of ``lidartouch poses build`` otherwise), made once per session."""
    from geoservice.poses.build import build_poses
    from geoservice.poses.cache import PoseCache
    from geoservice.poses.estimate import PoseBuildParams
    from geoservice.poses.plan import plan_drive

    base = tmp_path_factory.mktemp("pose_caches")

    @functools.cache
    def make(drive: Path, **fields) -> Path:
        path = base / f"{content_key(drive=str(drive), **fields)}.sqlite"
        params = PoseBuildParams(**fields)
        with PoseCache(path, params.to_dict()) as cache:
            build_poses([plan_drive(open_drive(drive), params)], cache, params, workers=2)
        return path

    return make


@pytest.fixture(scope="session")
def synth_root(synthetic_drive) -> Path:
    """The folder holding a 6-frame synthetic drive at KITTI size with two lead vehicles, raw layout."""
    return synthetic_drive(frames=6, seed=11, lead_vehicles=2).parents[1]


@pytest.fixture(scope="session")
def exact_cache(synth_root: Path, tmp_path_factory):
    """The synthetic drive of ``synth_root`` and a pose cache whose trajectory is its exact one."""
    drive = open_drive(synth_root)
    path = tmp_path_factory.mktemp("exact") / "poses.sqlite"
    with PoseCache(path, PoseBuildParams().to_dict()) as cache:
        traj = exact_trajectory(drive)
        cache.register_drive(drive.name, str(drive.path), drive.layout, len(traj))
        cache.replace_stage(drive.name, [], [], traj, set())
    return drive, path


def exact_trajectory(drive) -> dict:
    """T_world_cam per frame of a synthetic drive, exact."""
    return dict(enumerate(synthetic_ground_truth(drive.path)["T_world_cam"]))


@pytest.fixture(scope="session")
def synth_drive(synth_root: Path):
    return open_drive(synth_root)


@pytest.fixture(scope="session")
def synth_odometry(synthetic_drive):
    """The same drive as ``synth_drive`` written in the KITTI odometry layout."""
    return open_drive(synthetic_drive(frames=6, seed=11, lead_vehicles=2, layout="odometry"))


@pytest.fixture(scope="session")
def tiny_drive(synthetic_drive) -> Path:
    """A 6-frame synthetic drive at 192x64 with a lead vehicle: the training tests' drive."""
    return synthetic_drive(frames=6, seed=3, width=192, height=64, lead_vehicles=1)


# --- the real drive's pose cache, built once by README.md's command line ------------------------------

# The pose build of the real drive that README.md shows (tests/test_readme_commands.py checks that it
# stands there): every pair t -> t+-1, with the +-2 pairs in the smoothing graph.
README_POSE_BUILD = ["--offsets", "-1,1", "--graph-offsets", "-2,2"]


@dataclass(frozen=True)
class CommandRun:
    path: Path
    returncode: int
    stderr: str


@pytest.fixture(scope="session")
def real_pose_build(real_drive_path: Path, tmp_path_factory) -> CommandRun:
    """``lidartouch poses build`` of the real drive as README.md writes it, run once (the console
    script, a process of its own): the cache it wrote, its exit code and standard error."""
    cache = tmp_path_factory.mktemp("real_poses") / "poses.sqlite"
    r = subprocess.run([lidartouch_command(), "poses", "build", "--drive", str(real_drive_path), "--cache", str(cache),
                        *README_POSE_BUILD, "-q"], capture_output=True, text=True, timeout=600)
    return CommandRun(cache, r.returncode, r.stderr)


@pytest.fixture(scope="session")
def real_pose_cache(real_pose_build: CommandRun) -> Path:
    """The pose cache of the real drive: 4 beams, sources at -1 and +1 (what the training configs use)."""
    assert real_pose_build.returncode == 0, real_pose_build.stderr
    return real_pose_build.path


# --- small trained checkpoints, one per network -----------------------------------------------------------

@pytest.fixture(scope="session")
def trained(real_drive, real_pose_cache: Path, tmp_path_factory):
    """``trained(arch)``: the :class:`learning_check.Overfit` of that network on one real frame (the
    learning-path check of tests/test_learning_path.py, seed 0), trained once per session; its
    checkpoint is the session's small checkpoint of that network."""
    from learning_check import overfit_one_frame

    base = tmp_path_factory.mktemp("trained")
    return functools.cache(lambda arch: overfit_one_frame(arch, real_drive, real_pose_cache, base / arch, seed=0))


@pytest.fixture(scope="session")
def trained_checkpoint(trained) -> Path:
    """The session's small Monodepth2-L checkpoint (64x192, trained on frame 10 of the real drive)."""
    return trained("monodepth2l").checkpoint


@dataclass(frozen=True)
class Export:
    path: Path
    summary: str


@pytest.fixture(scope="session")
def exported(trained, tmp_path_factory):
    """``exported(arch)``: ``lidartouch export`` of ``trained(arch)``'s checkpoint (made once per session):
    the ONNX file and the summary line the command printed."""
    from api.cli.main import main

    base = tmp_path_factory.mktemp("onnx")

    @functools.cache
    def make(arch: str) -> Export:
        out, printed = base / f"{arch}.onnx", io.StringIO()
        with contextlib.redirect_stdout(printed):
            assert main(["export", "--checkpoint", str(trained(arch).checkpoint), "--out", str(out)]) == 0
        return Export(out, printed.getvalue())

    return make
