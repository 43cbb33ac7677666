"""The learning tier (``make test-learning``): LiDARTouch-Monodepth2-L (PnP poses, photometric + masked
4-beam LiDAR) trained on frames 1-34 of the real drive (100 steps at 96x320, batch 4), judged without
rescaling against the 64-beam scans of frames it trained on: through the service where the upload holds
no LiDAR, and for its metric scale with ``lidartouch evaluate``. (On frames 36-49, which it never saw,
it is far worse: docs/testing.md.)"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from learning_check import held_out_pixels, median_rel

from api.cli.main import main
from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import decode_depth_png

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[1]
TRAIN = range(1, 35)
JUDGED = (2, 10, 18, 26, 34)
STEPS = 100
# Bounds from the measured run (docs/testing.md: held-out 0.256, AbsRel 0.349, scale 1.38 on frames it
# trained on). They show that 100 steps learn depth at roughly the LiDAR's scale (an untrained network
# answers 3.2 m everywhere: AbsRel 0.73), not that the depth is good: it loses to interpolating the
# 4-beam input (AbsRel 0.11-0.12), which is the prior's work (configs/cpu_recipe.yaml); 200 steps or
# lr 5e-4 measured worse.
HELD_OUT_REL = 0.30
ABS_REL = 0.40
SCALE = (0.7, 1.5)


@pytest.fixture(scope="module")
def checkpoint(real_drive, real_pose_cache: Path, tmp_path_factory) -> Path:
    from learn.config import load_config
    from learn.training.trainer import Training, build_dataset, with_resolution

    cfg = with_resolution(load_config(REPO / "configs" / "lidartouch_monodepth2l.yaml",
                                      [f"optim.max_steps={STEPS}", "optim.lr=2e-4", "data.batch_size=4",
                                       "run.checkpoint_every=50", "run.precision=fp32", "data.cache_images=true"]),
                          96, 320)
    dataset = build_dataset(cfg, [real_drive], real_pose_cache, samples=[(0, t) for t in TRAIN])
    return Training.create(cfg, dataset, tmp_path_factory.mktemp("md2l") / "run").run().last


def test_served_depth_agrees_with_the_64_beam_scan_between_the_rings(checkpoint: Path, real_drive,
                                                                     record_property) -> None:
    from learn.data.ground_truth import ground_truth_depth

    frame = 10
    files = {"image": image_upload(real_drive, frame), **lidar_uploads(real_drive, frame)}
    with serve_in_background(Settings(checkpoint=checkpoint, compute_threads=2)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        r = client.post("/v1/depth", files=files)
    assert r.status_code == 200, r.text
    depth = decode_depth_png(r.content)
    lidar = frame_sparse_depth(real_drive, frame, SparsifyParams(beams=4))[0].depth
    scan, _ = ground_truth_depth(real_drive, frame, "velodyne")
    rel = median_rel(depth, scan, held_out_pixels(lidar, scan))
    record_property("held_out_rel", round(rel, 4))
    assert rel < HELD_OUT_REL, f"median relative error at the held-out 64-beam pixels {rel:.3f}"


def test_the_depth_is_metric(checkpoint: Path, real_drive, data_root: Path, tmp_path: Path, capsys,
                             record_property) -> None:
    split = tmp_path / "frames.txt"
    split.write_text("".join(f"2011_09_26/{real_drive.path.name}/image_02/data/{f:010d}.png\n" for f in JUDGED))
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--kitti-root", str(data_root / "kitti_raw"),
                 "--split", str(split), "--gt", "velodyne", "--json", "-q"]) == 0
    metric = json.loads(capsys.readouterr().out)["metric"]
    assert metric["count"] == len(JUDGED)
    for name in ("abs_rel", "rmse", "a1", "scale_ratio_median"):
        record_property(name, round(metric[name], 4))
    assert metric["abs_rel"] < ABS_REL, metric
    assert SCALE[0] < metric["scale_ratio_median"] < SCALE[1], metric
    assert np.isfinite(metric["rmse"])
