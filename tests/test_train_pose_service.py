"""Training with ``pose.source: service``: the trainer reads its poses from a running ``lidartouch serve``
(uvicorn on 127.0.0.1), in batches, as it would read them from the pose cache file."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from api.cli.main import main
from api.service.client_demo import BackgroundServer
from api.service.settings import Settings
from geoservice.synth.writer import write_synthetic_drive
from learn.checkpoint import load_checkpoint
from learn.runlog import read_metrics

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "lidartouch_monodepth2l.yaml")
STEPS = 12
COMMON = ["--height", "64", "--width", "192", "--set", "data.batch_size=2", "--set", "run.log_every=1",
          "--set", "run.bn_recalibration_batches=1", "--set", "run.checkpoint_every=2", "--max-steps", str(STEPS),
          "--set", "data.jitter=false", "--workers", "1", "-q"]


@pytest.fixture(scope="module")
def drive_and_cache(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("svc_train")
    drive = write_synthetic_drive(root, frames=24, seed=8, width=192, height=64, lead_vehicles=1, workers=2)
    cache = root / "poses.sqlite"
    assert main(["poses", "build", "--drive", str(drive), "--cache", str(cache), "--workers", "2", "-q"]) == 0
    return drive, cache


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


def test_training_refuses_a_service_that_is_down_or_lacks_the_drive(drive_and_cache, tmp_path, capsys) -> None:
    drive, _ = drive_and_cache
    args = ["train", "--config", CONFIG, "--drive", str(drive), *COMMON, "--set", "pose.service_retries=0"]
    assert main([*args, "--out", str(tmp_path / "down"), *_service("http://127.0.0.1:9")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot be reached" in err, err
    empty = tmp_path / "empty.sqlite"
    other = write_synthetic_drive(tmp_path / "other", frames=4, seed=9, width=192, height=64, workers=1,
                                  drive_id=2)
    assert main(["poses", "build", "--drive", str(other), "--cache", str(empty), "--workers", "1", "-q"]) == 0
    capsys.readouterr()
    server = BackgroundServer(Settings(pose_cache=empty))
    try:
        rc = main([*args, "--out", str(tmp_path / "lacks"), *_service(server.start())])
    finally:
        server.stop()
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "does not know the drive" in err, err
