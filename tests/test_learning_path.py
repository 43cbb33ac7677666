"""The learning path, end to end and deterministic, for every network: it overfits one real frame
(tests/learning_check.py), and its checkpoint gives one and the same depth through ``lidartouch
predict`` and ``POST /v1/depth`` (its ONNX export's depth against it: tests/test_export.py)."""

from __future__ import annotations

import io
from pathlib import Path

import httpx
import numpy as np
import pytest
from learning_check import FRAME, HELD_OUT_REL, LIDAR_REL, LOSS_RATIO, STEPS, overfit_one_frame

from api.cli.main import main
from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import decode_depth_png, read_depth_png
from learn.networks.depth_net import ARCHS, LIDAR_ARCHS

# A KITTI depth PNG holds metres x 256, rounded.
PNG_STEP = 1 / 256


def _check(run) -> None:
    assert len(run.losses) == STEPS
    assert run.loss_ratio <= LOSS_RATIO, f"{run.arch}: the loss fell only to {run.loss_ratio:.2f} of its start"
    assert run.lidar_rel < LIDAR_REL, f"{run.arch}: {run.lidar_rel:.3f} median relative error at its LiDAR pixels"
    assert run.held_out_rel < HELD_OUT_REL, f"{run.arch}: {run.held_out_rel:.3f} at the held-out 64-beam pixels"


@pytest.mark.parametrize("arch", ARCHS)
def test_each_network_overfits_one_real_frame(arch: str, trained, record_property) -> None:
    run = trained(arch)
    for name in ("loss_ratio", "lidar_rel", "held_out_rel", "seconds"):
        record_property(name, round(getattr(run, name), 4))
    _check(run)


@pytest.mark.learning
@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("arch", ARCHS)
def test_the_overfit_check_holds_for_other_seeds(arch: str, seed: int, real_drive, real_pose_cache: Path,
                                                 tmp_path: Path, record_property) -> None:
    run = overfit_one_frame(arch, real_drive, real_pose_cache, tmp_path / "run", seed=seed)
    for name in ("loss_ratio", "lidar_rel", "held_out_rel", "seconds"):
        record_property(name, round(getattr(run, name), 4))
    _check(run)


@pytest.mark.parametrize("arch", ARCHS)
def test_a_checkpoint_gives_one_depth_through_predict_and_the_service(arch: str, trained, real_drive,
                                                                       tmp_path: Path) -> None:
    from learn.deploy.inference import DepthPredictor

    checkpoint = trained(arch).checkpoint
    lidar = frame_sparse_depth(real_drive, FRAME, SparsifyParams(beams=4))[0]
    K = real_drive.calibration.K
    want = DepthPredictor.load(checkpoint, "cpu", "fp32").predict(real_drive.image(FRAME), lidar, K)
    assert want.shape == (375, 1242) and want.max() < 256

    png = tmp_path / "depth.png"
    assert main(["predict", "--checkpoint", str(checkpoint), "--image", str(real_drive.image_path(FRAME)),
                 "--scan", str(real_drive.scan_path(FRAME)), "--calib", str(real_drive.path.parent), "--precision",
                 "fp32", "--out", str(png)]) == 0
    by_cli = read_depth_png(png)
    assert np.abs(by_cli - want).max() <= PNG_STEP / 2 + 1e-6

    files = {"image": image_upload(real_drive, FRAME), **lidar_uploads(real_drive, FRAME)}
    with serve_in_background(Settings(checkpoint=checkpoint, precision="fp32", compute_threads=1)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        models = client.get("/v1/models").json()["models"]
        assert [m["name"] for m in models] == ["default", "classical"] and models[0]["info"]["arch"] == arch
        assert models[0]["needs_lidar"] == (arch in LIDAR_ARCHS)
        npy = client.post("/v1/depth", files=files, params={"format": "npy"})
        assert npy.status_code == 200, npy.text
        by_service = np.load(io.BytesIO(npy.content), allow_pickle=False)
        as_png = client.post("/v1/depth", files=files)
        without = client.post("/v1/depth", files={"image": files["image"]})
    np.testing.assert_allclose(by_service, want, rtol=1e-5, atol=1e-6)
    assert np.abs(decode_depth_png(as_png.content) - by_cli).max() <= PNG_STEP + 1e-6
    if arch in LIDAR_ARCHS:
        assert without.status_code == 422 and "needs LiDAR" in without.json()["detail"]
    else:
        assert without.status_code == 200

