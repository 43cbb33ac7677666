"""``lidartouch predict`` over a drive, a folder of images and a video in one process, and the same from
the service's Python client: every frame's PNG is the single-frame prediction of that frame."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import lidartouch_command

from api.cli.main import main
from api.client.in_process import BackgroundServer
from api.client.service import ServiceClient
from api.frames.source import DriveFrames
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import read_depth_png
from learn.deploy.inference import DepthPredictor

FRAMES = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def single(real_drive, trained_checkpoint):
    """The one-frame predictions (metres, as a KITTI depth PNG stores them) of FRAMES."""
    predictor = DepthPredictor.load(trained_checkpoint, "cpu", "auto")
    out = {}
    for f in FRAMES:
        sparse = frame_sparse_depth(real_drive, f, SparsifyParams(beams=predictor.spec.beams))[0]
        depth = predictor.predict(real_drive.image(f), sparse, real_drive.calibration.K)
        out[f] = np.round(np.clip(depth, 0, 65535 / 256) * 256) / 256
    return out


def _written(folder: Path, name: str) -> np.ndarray:
    return read_depth_png(folder / f"{name}.png")


def test_predict_a_drive_in_one_process(real_drive_path, trained_checkpoint, single, tmp_path, capsys) -> None:
    out = tmp_path / "drive"
    assert main(["predict", "--checkpoint", str(trained_checkpoint), "--drive", str(real_drive_path),
                 "--frames", "0:3", "--out", str(out), "--quiet"]) == 0
    for f in FRAMES:
        np.testing.assert_allclose(_written(out, f"{f:010d}"), single[f], atol=1 / 256 + 1e-6)
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames"] == 4 and summary["skipped"] == 0 and summary["network_frames_per_s"] > 0
    assert summary["model"]["arch"] == "monodepth2l" and summary["lanes"] == (2 if torch.get_num_threads() >= 2 else 1)
    assert "4 frames in" in capsys.readouterr().out
    # Again with --skip-existing: only the removed frames are made again, each as it was.
    for f in (0, 2):
        (out / f"{f:010d}.png").unlink()
    (out / "0000000003.png").write_bytes(b"kept as it is")
    assert main(["predict", "--checkpoint", str(trained_checkpoint), "--drive", str(real_drive_path),
                 "--frames", "0:3", "--out", str(out), "--quiet", "--skip-existing"]) == 0
    summary = json.loads((out / "predict.json").read_text())
    assert (summary["frames"], summary["skipped"]) == (2, 2)
    assert (out / "0000000003.png").read_bytes() == b"kept as it is"
    for f in (0, 2):
        np.testing.assert_allclose(_written(out, f"{f:010d}"), single[f], atol=1 / 256 + 1e-6)


def test_frames_in_lanes_are_the_frames_of_one_forward(real_drive, trained_checkpoint, exported) -> None:
    """in_lanes: each frame of a batch on a thread of its own, torch's threads divided among them for the
    block and put back; the same depth as the batch's one forward. ONNX Runtime and a compiled network
    stay one forward."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        predictor = DepthPredictor.load(trained_checkpoint, "cpu", "fp32")
        torch.set_num_threads(2)   # (load sets the process's CPUs)
        batch = []
        for f in (0, 1):
            sparse = frame_sparse_depth(real_drive, f, SparsifyParams(beams=predictor.spec.beams))[0]
            batch.append(predictor.inputs(real_drive.image(f), sparse, real_drive.calibration.K))
        sizes = [real_drive.image(0).shape[:2]] * 2
        together = predictor.predict_batch(batch, sizes)
        with predictor.in_lanes(2) as lanes:
            assert lanes == predictor.lanes == 2 and torch.get_num_threads() == 1
            apart = predictor.predict_batch(batch, sizes)
        assert predictor.lanes == 1 and torch.get_num_threads() == 2
        for a, b in zip(apart, together, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5)
        assert not np.allclose(apart[0], apart[1], rtol=1e-2)   # each lane its own frame
        for other in (DepthPredictor.load(exported("monodepth2l").path),
                      DepthPredictor.load(trained_checkpoint, "cpu", "fp32", compile=True)):
            before = torch.get_num_threads()
            with other.in_lanes(2) as lanes:
                assert lanes == other.lanes == 1 and torch.get_num_threads() == before
    finally:
        torch.set_num_threads(threads)


def test_the_installed_command_leaves_quickly_with_its_output_whole(real_drive_path, trained_checkpoint, single,
                                                                    tmp_path) -> None:
    """predict leaves without the interpreter's teardown (api.cli.main.QUICK_EXIT): what it printed
    into a pipe, its PNGs, its summary and its exit status are all there."""
    out = tmp_path / "quick"
    done = subprocess.run([lidartouch_command(), "predict", "--checkpoint", str(trained_checkpoint), "--drive",
                           str(real_drive_path), "--frames", "0:3", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"{out}: 4 frames in") and done.stdout.endswith("\n")
    assert json.loads((out / "predict.json").read_text())["frames"] == 4
    for f in FRAMES:
        np.testing.assert_allclose(_written(out, f"{f:010d}"), single[f], atol=1 / 256 + 1e-6)
    bad = subprocess.run([lidartouch_command(), "predict", "--checkpoint", str(trained_checkpoint), "--drive",
                          str(real_drive_path), "--frames", "9999", "--out", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.startswith("lidartouch predict: error:")


def test_predict_a_folder_of_images_with_their_scans(real_drive, trained_checkpoint, single, tmp_path,
                                                     capsys) -> None:
    images, scans, out = tmp_path / "images", tmp_path / "scans", tmp_path / "out"
    images.mkdir()
    scans.mkdir()
    for f in FRAMES:
        shutil.copy(real_drive.image_path(f), images / f"frame{f}.png")
        shutil.copy(real_drive.scan_path(f), scans / f"frame{f}.bin")
    calib = str(real_drive.path.parent)
    args = ["predict", "--checkpoint", str(trained_checkpoint), "--images", str(images), "--calib", calib,
            "--out", str(out), "--quiet"]
    # A LiDAR model without the scans is refused before anything is written.
    assert main(args) == 2
    assert "needs the LiDAR" in capsys.readouterr().err and not out.exists()
    assert main([*args, "--scans", str(scans)]) == 0
    for f in FRAMES:
        np.testing.assert_allclose(_written(out, f"frame{f}"), single[f], atol=1 / 256 + 1e-6)
    # A corrupt image stops the run with its name; the frames before it are written whole.
    (images / "frame2.png").write_bytes(b"not a png")
    shutil.rmtree(out)
    assert main([*args, "--scans", str(scans)]) == 2
    assert "frame2.png" in capsys.readouterr().err
    assert {p.name for p in out.glob("*.png")} == {"frame0.png", "frame1.png"}
    # The same inside a batch (predict runs two frames per forward): frame 0 is still written.
    shutil.copy(real_drive.image_path(2), images / "frame2.png")
    (images / "frame1.png").write_bytes(b"not a png")
    shutil.rmtree(out)
    assert main([*args, "--scans", str(scans)]) == 2
    assert "frame1.png" in capsys.readouterr().err
    assert {p.name for p in out.glob("*.png")} == {"frame0.png"}
    # A scan missing for an image is said up front.
    (scans / "frame3.bin").unlink()
    assert main([*args, "--scans", str(scans)]) == 2
    assert "1 of 4 images have no scan named after them, first frame3.bin" in capsys.readouterr().err


def test_predict_a_video(real_drive, tmp_path, trained) -> None:
    video = tmp_path / "drive.avi"
    first = real_drive.image(0)
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    for f in FRAMES:
        writer.write(np.ascontiguousarray(real_drive.image(f)[:, :, ::-1]))
    writer.release()
    checkpoint = trained("monodepth2").checkpoint           # a camera-only network: no scans for a video
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(checkpoint), "--video", str(video), "--out", str(out),
                 "--quiet"]) == 0
    predictor = DepthPredictor.load(checkpoint, "cpu", "auto")
    capture = cv2.VideoCapture(str(video))
    for i in range(len(FRAMES)):
        ok, bgr = capture.read()
        assert ok
        want = predictor.predict(np.ascontiguousarray(bgr[:, :, ::-1]))
        np.testing.assert_allclose(_written(out, f"{i:06d}"), want, atol=1 / 256 + 1e-6)
    capture.release()
    assert json.loads((out / "predict.json").read_text())["frames"] == len(FRAMES)


def test_the_service_client_predicts_a_drive(real_drive, trained_checkpoint, single, tmp_path) -> None:
    server = BackgroundServer(Settings(checkpoint=trained_checkpoint))
    url = server.start()
    try:
        with ServiceClient(url) as client:
            summary = client.depth_frames(DriveFrames(real_drive, FRAMES), tmp_path / "out", progress=False)
    finally:
        server.stop()
    assert summary.frames == len(FRAMES) and summary.network_s is None
    for f in FRAMES:
        np.testing.assert_allclose(_written(tmp_path / "out", f"{f:010d}"), single[f], atol=1 / 256 + 1e-6)
