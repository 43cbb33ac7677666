"""Every depth-completion network of the paper through the whole stack: a short LiDARTouch training
on the real drive, its checkpoint served by a real uvicorn, ``POST /v1/depth`` on a real frame with
its scan, the depth checked against the frame's 4-beam LiDAR, and ``/v1/models`` naming the network."""

from __future__ import annotations

from dataclasses import dataclass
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
# photometric + masked L4) without the LiDAR dilation (which pays off over longer runs), lr 1e-3,
# ResNet-18 bodies, channels-last, the trainer's precision "auto". This is a test of the stack, not of
# accuracy. Where the CPU computes bf16 natively (AMX, AVX-512 bf16) the run is bf16 at 96x320, batch 4;
# elsewhere it is fp32, whose steps of the full-resolution networks cost ~10x more (S2D at 96x320 batch 4:
# 10 s of forward + backward on a 2-core AVX2 CPU), so the run is at 64x192, batch 2. Steps per network
# from measured runs of each kind (fp32 at 64x192: NLSPN 0.086 after 160 steps, above 0.15 after 80; SAN passes
# with the bf16 steps; S2D's 100-step fp32 run is chaotic: 0.071 or 0.300 for jitters that differ by 1e-6, 0.111
# after 160 steps). ACMNet is not here: it does not get within 15 % in a short run (median
# relative error 0.624 after 150 such steps, 0.17-0.19 after 100 in another run; see the closing note of
# issue 10).
@dataclass(frozen=True)
class ShortRun:
    """The short training of one kind of CPU: (height, width), batch size, steps per network."""

    size: tuple[int, int]
    batch: int
    steps: dict[str, int]


BF16_RUN = ShortRun((96, 320), 4, {"s2d": 100, "nlspn": 80, "san": 80})
FP32_RUN = ShortRun((64, 192), 2, {"s2d": 160, "nlspn": 160, "san": 80})
FRAME = 10


def train_short(arch: str, drive, poses: Path, out: Path) -> Path:
    from learn.config import load_config
    from learn.precision import cpu_has_bf16
    from learn.trainer import Training, build_dataset, with_resolution

    run = BF16_RUN if cpu_has_bf16() else FP32_RUN
    cfg = with_resolution(load_config(REPO / "configs" / f"lidartouch_{arch}.yaml",
                                      [f"optim.max_steps={run.steps[arch]}", "optim.lr=1e-3",
                                       f"data.batch_size={run.batch}", "model.num_layers=18",
                                       "loss.lidar_dilation=0", "run.checkpoint_every=1000", "run.precision=auto",
                                       "run.channels_last=true", "data.cache_images=true"]), *run.size)
    return Training.create(cfg, build_dataset(cfg, [drive], poses), out).run().last


@pytest.mark.parametrize("arch", sorted(BF16_RUN.steps))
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
