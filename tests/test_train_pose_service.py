"""Training with ``pose.source: service``: the trainer reads its poses from a running ``lidartouch serve``
(uvicorn on 127.0.0.1), in batches, as it would read them from the pose cache file."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from api.cli.main import main
from api.client.in_process import BackgroundServer
from api.service.settings import Settings
from learn.checkpoint import load_checkpoint
from learn.training.runlog import read_metrics

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "lidartouch_monodepth2l.yaml")
STEPS = 8
COMMON = ["--height", "64", "--width", "192", "--set", "data.batch_size=2", "--set", "run.log_every=1",
          "--set", "run.bn_recalibration_batches=1", "--set", "run.checkpoint_every=2", "--max-steps", str(STEPS),
          "--set", "data.jitter=false", "--workers", "1", "-q",
          # the network does not matter here: the smallest one (camera-only, the config's LiDAR supervision)
          "--set", "model.arch=monodepth2"]


@pytest.fixture(scope="module")
def drive_and_cache(synthetic_drive, pose_cache_of) -> tuple[Path, Path]:
    # 10 targets: 5 steps of batch 2 before the poses of every target have been asked for once.
    drive = synthetic_drive(frames=12, seed=8, width=192, height=64, lead_vehicles=1)
    return drive, pose_cache_of(drive)


def _losses(run: Path) -> dict[int, float]:
    return {r["step"]: r["train/loss"] for r in read_metrics(run) if "train/loss" in r}


def _service(url: str) -> list[str]:
    # One target's two pairs per request, so that a run keeps asking while its first epoch lasts.
    return ["--set", "pose.source=service", "--set", f"pose.service_url={url}", "--set", "pose.service_batch=2"]


def test_service_poses_train_as_the_cache_file_does_and_a_lost_service_is_resumed(drive_and_cache, tmp_path,
                                                                                   capsys) -> None:
    drive, cache = drive_and_cache
    by_file = tmp_path / "pnp"
    assert main(["train", "--config", CONFIG, "--drive", str(drive), "--out", str(by_file), "--pose-cache",
                 str(cache), *COMMON]) == 0
    server = BackgroundServer(Settings(pose_cache=cache))
    by_service = tmp_path / "service"
    try:
        assert main(["train", "--config", CONFIG, "--drive", str(drive), "--out", str(by_service),
                     *_service(server.start()), *COMMON]) == 0
    finally:
        server.stop()
    want, got = _losses(by_file), _losses(by_service)
    assert sorted(want) == sorted(got) == list(range(1, STEPS + 1))
    for s in want:
        assert got[s] == pytest.approx(want[s], rel=1e-6, abs=1e-9), s

    # The service goes away after the checkpoint of step 2: the run stops with a one-line error ...
    interrupted = tmp_path / "interrupted"
    url = server.start()
    last = interrupted / "checkpoints" / "last.pt"

    def stop_after_first_checkpoint() -> None:
        deadline = time.monotonic() + 300
        while not last.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        server.stop()

    watcher = threading.Thread(target=stop_after_first_checkpoint)
    watcher.start()
    capsys.readouterr()
    try:
        rc = main(["train", "--config", CONFIG, "--drive", str(drive), "--out", str(interrupted), *_service(url),
                   "--set", "pose.service_retries=0", *COMMON])
    finally:
        watcher.join()
        server.stop()
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "cannot be reached" in err, err
    stopped_at = load_checkpoint(last).state.step
    assert 2 <= stopped_at < STEPS

    # ... and resumes from its checkpoint once the service is back (on another port), to the same losses.
    url = server.start()
    try:
        assert main(["train", "--config", CONFIG, "--drive", str(drive), "--out", str(interrupted), *_service(url),
                     *COMMON]) == 0
    finally:
        server.stop()
    resumed = _losses(interrupted)
    assert load_checkpoint(last).state.step == STEPS
    for s in range(stopped_at + 1, STEPS + 1):
        assert resumed[s] == pytest.approx(want[s], rel=1e-6, abs=1e-9), s


def test_training_refuses_a_service_that_is_down_or_lacks_the_drive(drive_and_cache, synthetic_drive, pose_cache_of,
                                                                    tmp_path, capsys) -> None:
    drive, _ = drive_and_cache
    args = ["train", "--config", CONFIG, "--drive", str(drive), *COMMON, "--set", "pose.service_retries=0"]
    assert main([*args, "--out", str(tmp_path / "down"), *_service("http://127.0.0.1:9")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot be reached" in err, err
    other = pose_cache_of(synthetic_drive(frames=4, seed=9, width=192, height=64, drive_id=2))
    capsys.readouterr()
    server = BackgroundServer(Settings(pose_cache=other))
    try:
        rc = main([*args, "--out", str(tmp_path / "lacks"), *_service(server.start())])
    finally:
        server.stop()
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "does not know the drive" in err, err
