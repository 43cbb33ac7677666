"""The learning tier (``make test-learning``): every depth-completion network of the paper through the
whole stack: a short LiDARTouch training on the real drive, its checkpoint served by a real uvicorn,
``POST /v1/depth`` on a real frame with its scan, the depth checked against the frame's 64-beam scan
where the upload holds no LiDAR, and ``/v1/models`` naming the network. Minutes per network: the
deterministic check of the same path, in seconds, is tests/test_learning_path.py."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from learning_check import held_out_pixels, median_rel

from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import decode_depth_png

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[1]
# A short run of the paper's objective for each completion network (PnP poses, photometric + masked L4, the
# configs' dilated LiDAR), ResNet-18 bodies, 64x192, batch 2, fp32 on every CPU, one learning rate for all:
# the overfit check's (tests/learning_check.py), at which Adam's first steps do not overshoot to the far end
# of the depth range as they do at 1e-3. A test of the stack on the frames it trained on, judged where the
# upload holds no LiDAR; the measured values are in docs/testing.md.
SIZE = (64, 192)
BATCH = 2
STEPS = 160
LR = 3e-4
ARCHS = ("acmnet", "nlspn", "s2d", "san")
FRAME = 10
HELD_OUT_REL = 0.30


def train_short(arch: str, drive, poses: Path, out: Path) -> Path:
    from learn.config import load_config
    from learn.training.trainer import Training, build_dataset, with_resolution

    cfg = with_resolution(load_config(REPO / "configs" / f"lidartouch_{arch}.yaml",
                                      [f"optim.max_steps={STEPS}", f"optim.lr={LR}",
                                       f"data.batch_size={BATCH}",
                                       f"model.num_layers={'null' if arch == 'acmnet' else 18}",
                                       "run.checkpoint_every=1000", "run.precision=fp32",
                                       "run.channels_last=false", "data.cache_images=true"]), *SIZE)
    return Training.create(cfg, build_dataset(cfg, [drive], poses), out).run().last


@pytest.mark.parametrize("arch", ARCHS)
def test_each_network_answers_depth_near_the_64_beam_scan(arch: str, real_drive, real_pose_cache: Path,
                                                          tmp_path: Path, record_property) -> None:
    from learn.data.ground_truth import ground_truth_depth

    checkpoint = train_short(arch, real_drive, real_pose_cache, tmp_path / "run")
    lidar = frame_sparse_depth(real_drive, FRAME, SparsifyParams(beams=4))[0].depth
    files = {"image": image_upload(real_drive, FRAME), **lidar_uploads(real_drive, FRAME)}
    with serve_in_background(Settings(checkpoint=checkpoint, compute_threads=2)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        models = client.get("/v1/models").json()["models"]
        assert [m["name"] for m in models] == ["default", "classical"]
        assert models[0]["info"]["arch"] == arch and models[0]["needs_lidar"]
        r = client.post("/v1/depth", files=files)
        assert r.status_code == 200, r.text
        r_without = client.post("/v1/depth", files={"image": files["image"]})
    assert r_without.status_code == 422 and "needs LiDAR" in r_without.json()["detail"]
    depth = decode_depth_png(r.content)
    assert depth.shape == lidar.shape
    # Judged where the upload holds no LiDAR (copying it would score nothing there): the pixels of the
    # 64-beam scan between the rings it was given.
    scan, _ = ground_truth_depth(real_drive, FRAME, "velodyne")
    held_out = held_out_pixels(lidar, scan)
    assert held_out.sum() > 5000
    rel = median_rel(depth, scan, held_out)
    record_property("held_out_rel", round(rel, 4))
    assert rel < HELD_OUT_REL, f"{arch}: median relative error at the held-out 64-beam pixels {rel:.3f}"
