"""``POST /v1/depth`` against a real uvicorn with the session's small Monodepth2-L checkpoint (trained on
frame 10 of the real drive: tests/learning_check.py), on that real KITTI frame."""

from __future__ import annotations

import io
import threading
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from learning_check import HELD_OUT_REL, held_out_pixels, median_rel

from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import decode_depth_png, encode_depth_png


@pytest.fixture(scope="module")
def client(trained_checkpoint: Path):
    with serve_in_background(Settings(checkpoint=trained_checkpoint, compute_threads=2)) as url, \
            httpx.Client(base_url=url, timeout=120) as c:
        yield c


@pytest.fixture(scope="module")
def frame(real_drive) -> dict:
    return {"image": image_upload(real_drive, 10), **lidar_uploads(real_drive, 10)}


@pytest.fixture(scope="module")
def lidar(real_drive) -> np.ndarray:
    """The 4-beam LiDAR depth of frame 10 (what the endpoint projects from the uploaded scan)."""
    return frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))[0].depth


def test_the_service_answers_what_the_predictor_computes(client, frame, lidar, real_drive, trained_checkpoint) -> None:
    from learn.deploy.inference import DepthPredictor

    scan_lidar = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))[0]   # the returns, sub-pixel
    # The service's default precision is the predictor's "auto" (bf16 where the CPU has it).
    want = DepthPredictor.load(trained_checkpoint, "cpu", "auto").predict(real_drive.image(10), scan_lidar)
    got = decode_depth_png(client.post("/v1/depth", files=frame).content)
    assert np.abs(got - np.clip(want, 0, 65535 / 256)).max() <= 0.5 / 256 + 1e-5


def test_depth_of_a_real_frame_is_a_kitti_png_that_agrees_with_its_64_beam_scan(client, frame, lidar,
                                                                                 real_drive) -> None:
    from learn.data.ground_truth import ground_truth_depth

    r = client.post("/v1/depth", files=frame)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    raw = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (375, 1242)  # a KITTI depth PNG of the image's size
    depth = decode_depth_png(r.content)
    # Judged where the upload holds no LiDAR: the 64-beam pixels between the rings it was given.
    scan, _ = ground_truth_depth(real_drive, 10, "velodyne")
    held_out = held_out_pixels(lidar, scan)
    assert held_out.sum() > 5000
    assert median_rel(depth, scan, held_out) < HELD_OUT_REL
    timing = dict(p.split(";dur=") for p in r.headers["server-timing"].split(", "))
    assert 0 < float(timing["compute"]) <= float(timing["total"])


def test_depth_formats(client, frame, lidar) -> None:
    png = decode_depth_png(client.post("/v1/depth", files=frame).content)
    r = client.post("/v1/depth", files=frame, params={"format": "npy"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    npy = np.load(io.BytesIO(r.content), allow_pickle=False)
    assert npy.dtype == np.float32 and npy.shape == (375, 1242)
    assert np.abs(npy - png).max() <= 0.5 / 256 + 1e-6  # the PNG is the same map at 1/256 m
    stats = client.post("/v1/depth", files=frame, params={"format": "json"}).json()
    assert stats["width"] == 1242 and stats["height"] == 375 and stats["lidar_pixels"] == int((lidar > 0).sum())
    assert 0 < stats["min_m"] <= stats["median_m"] <= stats["max_m"] and stats["model"]["needs_lidar"]
    at = lidar > 0
    assert abs(stats["lidar_abs_rel"] - float(np.mean(np.abs(npy[at] - lidar[at]) / lidar[at]))) < 1e-4
    assert stats["model_ms"] > 0
    preview = client.post("/v1/depth", files=frame, params={"preview": "true"})
    img = cv2.imdecode(np.frombuffer(preview.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert preview.headers["content-type"] == "image/png" and img.shape == (375, 1242, 3)
    both = client.post("/v1/depth", files=frame, params={"preview": "true", "format": "npy"})
    assert both.status_code == 200 and both.content == preview.content   # preview=true answers the preview


def test_depth_from_a_sparse_depth_png(client, frame, lidar, real_drive) -> None:
    K = real_drive.calibration.K
    files = {"image": frame["image"], "sparse_depth": ("10.png", encode_depth_png(lidar), "image/png")}
    data = {"fx": str(K[0, 0]), "fy": str(K[1, 1]), "cx": str(K[0, 2]), "cy": str(K[1, 2])}
    r = client.post("/v1/depth", files=files, data=data)
    assert r.status_code == 200, r.text
    by_scan = decode_depth_png(client.post("/v1/depth", files=frame).content)
    assert np.median(np.abs(decode_depth_png(r.content) - by_scan) / by_scan) < 0.01


def test_raw_pixels_and_a_sparse_depth_png_give_the_depth_of_the_png_files(client, frame, lidar, real_drive) -> None:
    pixels = io.BytesIO()
    np.save(pixels, real_drive.image(10), allow_pickle=False)
    sparse = ("10.png", encode_depth_png(lidar), "image/png")
    by_png = client.post("/v1/depth", files={"image": frame["image"], "sparse_depth": sparse},
                         params={"format": "npy"})
    by_npy = client.post("/v1/depth", files={"image": ("10.npy", pixels.getvalue(), "application/x-npy"),
                                             "sparse_depth": sparse}, params={"format": "npy"})
    assert by_png.status_code == by_npy.status_code == 200, by_npy.text
    assert np.array_equal(np.load(io.BytesIO(by_npy.content)), np.load(io.BytesIO(by_png.content)))
    bad = io.BytesIO()
    np.save(bad, real_drive.image(10).astype(np.float32), allow_pickle=False)
    r = client.post("/v1/depth", files={"image": ("10.npy", bad.getvalue()), "sparse_depth": sparse})
    assert r.status_code == 422 and "uint8" in r.json()["detail"]


def test_models_readiness_and_bad_depth_requests(client, frame) -> None:
    models = client.get("/v1/models").json()["models"]
    assert [m["name"] for m in models] == ["default", "classical"]
    assert models[0]["needs_lidar"] and models[0]["info"]["arch"]
    assert "/" not in models[0]["info"]["checkpoint"]  # no server paths in answers
    assert client.get("/readyz").json()["checks"]["model"] == "loaded"
    r = client.post("/v1/depth", files={"image": frame["image"]})
    assert r.status_code == 422 and "needs LiDAR" in r.json()["detail"]
    r = client.post("/v1/depth", files=frame | {"image": ("x.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)})
    assert r.status_code == 422 and r.json()["detail"].startswith("image:")
    r = client.post("/v1/depth", files=frame | {"scan": ("s.bin", frame["scan"][1][:-3])})
    assert r.status_code == 422 and "truncated" in r.json()["detail"]
    assert client.get("/healthz").status_code == 200


def test_concurrent_depth_requests_are_served_off_the_event_loop(client, frame, monkeypatch) -> None:
    """While the model is held busy (its prediction waits on a gate the test opens), the server still
    answers: the depth requests queue for the model, health checks do not."""
    from learn.deploy.inference import DepthPredictor

    busy, release = threading.Event(), threading.Event()
    predict = DepthPredictor.predict

    def held(self, *args, **kwargs):
        busy.set()
        assert release.wait(60), "the test never opened the gate"
        return predict(self, *args, **kwargs)

    monkeypatch.setattr(DepthPredictor, "predict", held)
    results: list[bytes] = []
    errors: list[str] = []

    def one() -> None:
        r = client.post("/v1/depth", files=frame)
        (results.append(r.content) if r.status_code == 200 else errors.append(r.text))

    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        assert busy.wait(60), "no request reached the model"
        health = client.get("/healthz", timeout=5)
        assert health.status_code == 200 and not results   # answered while every depth request waits
    finally:
        release.set()
        for t in threads:
            t.join()
    assert not errors and len(results) == 4
    assert all(r == results[0] for r in results)  # the locked model answers the same for the same frame


def test_auto_precision_is_bf16_only_where_the_cpu_computes_it(trained_checkpoint) -> None:
    from learn.deploy.inference import DepthPredictor
    from learn.precision import cpu_has_bf16

    auto = DepthPredictor.load(trained_checkpoint, "cpu", "auto")
    assert auto.precision == ("bfloat16" if cpu_has_bf16() else "fp32")
    assert DepthPredictor.load(trained_checkpoint, "cpu", "fp32").precision == "fp32"


def test_the_bf16_fast_path_stays_within_a_percent_of_fp32(real_drive, trained_checkpoint) -> None:
    """bf16 (channels-last, weights cast once, fp32 disparity heads) against fp32 on the trained
    checkpoint; asked for by name, so it runs in bf16 on every CPU (emulated, slower, where the CPU
    lacks native bf16)."""
    from learn.deploy.inference import DepthPredictor
    from learn.evaluation.evaluate import predict_frame

    fp32 = DepthPredictor.load(trained_checkpoint, "cpu", "fp32")
    bf16 = DepthPredictor.load(trained_checkpoint, "cpu", "bf16")
    assert bf16.precision == "bfloat16"
    want, got = predict_frame(fp32, real_drive, 10), predict_frame(bf16, real_drive, 10)
    rel = np.abs(got - want) / want
    assert rel.max() > 0   # it did compute in bf16
    assert np.percentile(rel, 99) < 0.01
