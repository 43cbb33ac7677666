"""Every depth-completion network of the paper through the whole stack: a short LiDARTouch training
on the real drive, its checkpoint served by a real uvicorn, ``POST /v1/depth`` on a real frame with
its scan, the depth checked against the frame's 4-beam LiDAR, and ``/v1/models`` naming the network."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest

from api.service.client_demo import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth_png import decode_depth_png
from geoservice.sparsify import SparsifyParams, frame_sparse_depth

REPO = Path(__file__).resolve().parents[1]
# A short run that gets every network near its LiDAR on this drive: the paper's objective (PnP poses,
# photometric + masked L4) without the LiDAR dilation (which pays off over longer runs),
# ResNet-18 bodies, 64x192 (the smallest size the networks take), batch 2. This is a test of the stack,
# not of accuracy. The run is the same on every CPU, fp32: a run that depended on the CPU (bf16 at 96x320
# with 80 NLSPN steps where the CPU computes bf16, fp32 at 64x192 with 160 elsewhere) gave NLSPN 0.180 on a
# CI machine. Steps and learning rate per network from measured runs of this one with two seeds each (a seed
# changes the initial weights, the batch order and the augmentation: a wider perturbation than another CPU's
# rounding, or a change of the jitter's arithmetic). Median relative error at frame 10 (frame 30), seeds 0 / 1:
# NLSPN, lr 5e-4: 0.048 (0.048) / 0.086 (0.055); at lr 1e-3 it was chaotic: 0.086 for seed 1, but seed 0
# failed in the suite here and on CI (0.180) after a change of the contrast jitter's rounding.
# S2D, lr 1e-3: 0.109 (0.271) / 0.116 (0.161); 100 steps are chaotic (0.071 or 0.300 for jitters 1e-6 apart).
# SAN, lr 5e-4: 0.040 (0.052) / 0.032 (0.050); lr 1e-3 gave 0.049 (0.058) / 0.149 (0.112), and 0.142 (0.088) /
# 0.061 (0.063) after 80 steps.
# ACMNet, lr 5e-4: 0.103 (0.093) / 0.066 (0.049) since its disparity heads start unsaturated
# (learn/networks/acmnet.py); before that fix 0.322 (0.300) for seed 0, and 0.624 after 150 steps at lr 1e-3.
# Its 160 steps take 10-16 minutes on a 2-core AVX2 CPU, the longest test of the suite.
# Channels-last stays on, as in every run above, although in contiguous fp32 a step of NLSPN / S2D takes 23 / 18 %
# less time on such a CPU: the outcome of 160 steps is chaotic in the arithmetic, and contiguous, NLSPN's seed 0
# gave 0.176 (0.140) and ACMNet's 0.109 (0.082).
SIZE = (64, 192)
BATCH = 2
STEPS = 160
LR = {"acmnet": 5e-4, "s2d": 1e-3, "nlspn": 5e-4, "san": 5e-4}
FRAME = 10


def train_short(arch: str, drive, poses: Path, out: Path) -> Path:
    from learn.config import load_config
    from learn.trainer import Training, build_dataset, with_resolution

    cfg = with_resolution(load_config(REPO / "configs" / f"lidartouch_{arch}.yaml",
                                      [f"optim.max_steps={STEPS}", f"optim.lr={LR[arch]}",
                                       f"data.batch_size={BATCH}", "model.num_layers=18",
                                       "loss.lidar_dilation=0", "run.checkpoint_every=1000", "run.precision=fp32",
                                       "run.channels_last=true", "data.cache_images=true"]), *SIZE)
    return Training.create(cfg, build_dataset(cfg, [drive], poses), out).run().last


@pytest.mark.parametrize("arch", sorted(LR))
def test_each_network_answers_depth_near_its_lidar(arch: str, real_drive, real_pose_cache: Path,
                                                   tmp_path: Path) -> None:
    checkpoint = train_short(arch, real_drive, real_pose_cache, tmp_path / "run")
    lidar = frame_sparse_depth(real_drive, FRAME, SparsifyParams(beams=4))[0].depth
    files = {"image": image_upload(real_drive, FRAME), **lidar_uploads(real_drive, FRAME)}
    with serve_in_background(Settings(checkpoint=checkpoint, compute_threads=2)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        models = client.get("/v1/models").json()["models"]
        assert [m["info"]["arch"] for m in models] == [arch] and models[0]["needs_lidar"]
        r = client.post("/v1/depth", files=files)
        assert r.status_code == 200, r.text
        r_without = client.post("/v1/depth", files={"image": files["image"]})
    assert r_without.status_code == 422 and "needs LiDAR" in r_without.json()["detail"]
    depth = decode_depth_png(r.content)
    assert depth.shape == lidar.shape
    at = lidar > 0
    rel = np.abs(depth[at] - lidar[at]) / lidar[at]
    assert at.sum() > 1000
    assert np.median(rel) < 0.15, f"{arch}: median relative error at the LiDAR pixels {np.median(rel):.3f}"
