"""Classical completion: exact on a flat road between the rings, nearest fill against brute force."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geoservice.depth.completion import nearest_fill, ring_interpolation

W, H = 320, 120
K = np.array([[200.0, 0, 159.5], [0, 200.0, 40.0], [0, 0, 1]])
CAMERA_HEIGHT = 1.65   # metres above a flat road; camera y points down


def _road_rings(elevations_deg=(-2.0, -4.0, -7.0, -11.0)):
    """Points of LiDAR rings on a flat road, seen by camera K: (uv, z, ring)."""
    uv, z, ring = [], [], []
    for r, el in enumerate(np.radians(elevations_deg)):
        az = np.radians(np.linspace(-40, 40, 60))
        rng = CAMERA_HEIGHT / np.sin(-el)          # range to the road along this elevation
        x = rng * np.cos(el) * np.sin(az)
        zz = rng * np.cos(el) * np.cos(az)
        y = np.full_like(x, CAMERA_HEIGHT)
        p = (K @ np.stack([x, y, zz])).T
        uv.append(p[:, :2] / p[:, 2:])
        z.append(zz)
        ring.append(np.full(len(az), r))
    return np.concatenate(uv), np.concatenate(z), np.concatenate(ring)


def _sorted(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(uv[:, 0])
    return uv[order, 0], uv[order, 1]


def _road_depth(u, v):
    """Camera depth of the road at pixel (u, v): z = f h / (v - cy) below the horizon."""
    return K[1, 1] * CAMERA_HEIGHT / (v - K[1, 2])


def test_rings_are_exact_on_a_flat_road_between_the_rings_and_held_outside() -> None:
    uv, z, ring = _road_rings()
    dense = ring_interpolation(uv, z, ring, (W, H))
    assert dense.shape == (H, W) and dense.dtype == np.float32
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    # Rows strictly between the top and the lowest ring, in the columns all rings span.
    u_lo = max(uv[ring == r, 0].min() for r in range(4))
    u_hi = min(uv[ring == r, 0].max() for r in range(4))
    top, low = uv[ring == 0, 1].max(), uv[ring == 3, 1].min()
    between = (vv > top) & (vv < low) & (uu > u_lo) & (uu < u_hi)
    assert between.sum() > 2000
    rel = np.abs(dense[between] - _road_depth(uu[between], vv[between])) / _road_depth(uu[between], vv[between])
    assert rel.max() < 1e-5
    # Above the top ring every row holds the top ring's depth, below the lowest the lowest ring's.
    c = W // 2
    top_row = int(np.floor(uv[ring == 0, 1].min())) - 1
    assert np.all(dense[:top_row, c] == dense[top_row, c])
    low_row = int(np.ceil(uv[ring == 3, 1].max())) + 1
    assert np.all(dense[low_row:, c] == dense[low_row, c])
    # Depth (not inverse depth) linear between the rings is off by per cent here: the scene tells them apart.
    v_rings = np.array([np.interp(c, *_sorted(uv[ring == r])) for r in range(4)])
    rows = np.arange(int(np.ceil(v_rings[0])), int(np.floor(v_rings[3])) + 1, dtype=np.float64)
    linear_depth = np.interp(rows, v_rings, _road_depth(c, v_rings))
    assert (np.abs(linear_depth - _road_depth(c, rows)) / _road_depth(c, rows)).max() > 0.01


def test_the_ground_plane_below_the_lowest_ring_is_exact_on_a_flat_road_and_held_over_an_obstacle() -> None:
    uv, z, ring = _road_rings()
    held = ring_interpolation(uv, z, ring, (W, H))
    ground = ring_interpolation(uv, z, ring, (W, H), ground=True)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    u_lo = max(uv[ring == r, 0].min() for r in range(4))
    u_hi = min(uv[ring == r, 0].max() for r in range(4))
    below = (vv > uv[ring == 3, 1].max() + 1) & (uu > u_lo) & (uu < u_hi)
    assert below.sum() > 1000
    truth = _road_depth(uu[below], vv[below])
    assert (np.abs(ground[below] - truth) / truth).max() < 1e-5
    assert (np.abs(held[below] - truth) / truth).max() > 0.1          # holding the lowest ring is far off
    assert np.array_equal(ground[~below & (vv < uv[ring == 3, 1].min())], held[~below & (vv < uv[ring == 3, 1].min())])
    # A wall on the lowest ring (its depth no nearer than the ring above): inverse depth does not grow
    # downwards there, so the lowest ring is held, as without the ground plane.
    wall = z.copy()
    wall[ring == 3] = z[ring == 2].max() * 1.1
    assert np.array_equal(ring_interpolation(uv, wall, ring, (W, H), ground=True),
                          ring_interpolation(uv, wall, ring, (W, H)))


def test_rings_without_points_are_empty() -> None:
    assert not ring_interpolation(np.zeros((0, 2)), np.zeros(0), np.zeros(0), (8, 4)).any()


def test_nearest_fill_takes_a_nearest_lidar_pixel() -> None:
    rng = np.random.default_rng(3)
    depth = np.zeros((40, 60), dtype=np.float32)
    ys, xs = rng.integers(0, 40, 25), rng.integers(0, 60, 25)
    depth[ys, xs] = rng.uniform(2, 80, 25).astype(np.float32)
    filled = nearest_fill(depth)
    seeds = np.argwhere(depth > 0)
    vv, uu = np.mgrid[0:40, 0:60]
    d2 = (vv[..., None] - seeds[:, 0]) ** 2 + (uu[..., None] - seeds[:, 1]) ** 2   # (H, W, S)
    nearest = np.sqrt(d2.min(axis=-1))
    # The distance to the seed whose depth each pixel took (depths are unique per seed).
    chosen = np.argmax(filled[..., None] == depth[seeds[:, 0], seeds[:, 1]], axis=-1)
    took = np.sqrt(np.take_along_axis(d2, chosen[..., None], -1)[..., 0])
    assert np.all(depth[depth > 0] == filled[depth > 0])
    assert np.all(took <= nearest * 1.05 + 1e-9)
    assert (took == nearest).mean() > 0.95
    assert not nearest_fill(np.zeros((3, 4))).any()


def test_nearest_fill_of_one_point_is_constant() -> None:
    depth = np.zeros((10, 12), dtype=np.float32)
    depth[4, 7] = 5.0
    assert np.all(nearest_fill(depth) == 5.0)


def test_complete_writes_the_rings_completion_of_each_frame_near_its_64_beam_scan(real_excerpt, tmp_path,
                                                                                   capsys) -> None:
    """``lidartouch complete`` on three real frames: each PNG is the ring interpolation of the frame's
    4 beams (to the PNG's 1/256 m), dense, and near the 64-beam scan it never saw (measured on drive
    0009: AbsRel 0.106 over 11 frames)."""
    from api.cli.main import main
    from geoservice.depth.completion import complete
    from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
    from geoservice.kitti.depth_png import read_depth_png
    from geoservice.kitti.drive import open_drive
    from learn.data.ground_truth import ground_truth_depth
    from learn.evaluation.metrics import compute_depth_metrics

    drive = open_drive(next((real_excerpt(3) / "kitti_raw").glob("*/*_sync")))
    out = tmp_path / "rings"
    assert main(["complete", "--drive", str(drive.path), "--beams", "4", "--method", "rings", "--out", str(out),
                 "-q", "--workers", "1"]) == 0
    assert "complete (rings)" in capsys.readouterr().out
    for frame in drive.scan_frames:
        written = read_depth_png(out / f"{frame:010d}.png")
        sd = frame_sparse_depth(drive, frame, SparsifyParams(beams=4))[0]
        want = complete(sd, "rings")
        assert np.abs(written - want).max() <= 0.5 / 256 + 1e-6
        assert (written > 0).all()
        gt, _ = ground_truth_depth(drive, frame, "velodyne")
        assert compute_depth_metrics(written, gt).abs_rel < 0.15
    # Another method in the same folder is refused, not mixed in.
    assert main(["complete", "--drive", str(drive.path), "--method", "nearest", "--out", str(out), "-q"]) != 0


def test_the_classical_predictor_scores_like_a_model_in_evaluate_drive(real_drive) -> None:
    """``evaluate_drive`` of the ring interpolation: per-frame metrics of its completion against the
    64-beam scan, averaged like a network's (and better than the nearest fill on these frames)."""
    from geoservice.depth.completion import complete
    from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
    from learn.data.ground_truth import ground_truth_depth
    from learn.evaluation.classical import ClassicalPredictor
    from learn.evaluation.evaluate import evaluate_drive
    from learn.evaluation.metrics import compute_depth_metrics

    frames = [5, 20]
    rings = evaluate_drive(ClassicalPredictor("rings"), real_drive, frames, gt_source="velodyne")
    by_hand = [compute_depth_metrics(complete(frame_sparse_depth(real_drive, f, SparsifyParams(beams=4))[0], "rings"),
                                     ground_truth_depth(real_drive, f, "velodyne")[0]).abs_rel for f in frames]
    assert rings.metric.count == 2
    assert abs(rings.metric.abs_rel - np.mean(by_hand)) < 1e-9
    nearest = evaluate_drive(ClassicalPredictor("nearest"), real_drive, frames, gt_source="velodyne")
    assert rings.metric.abs_rel < nearest.metric.abs_rel


def test_evaluate_prints_the_classical_completions_beside_the_model(real_excerpt, tmp_path, capsys) -> None:
    """``lidartouch evaluate`` scores, on the model's own frames, the classical completions of the same
    4-beam input: in its table and under "classical" in its JSON, the values of ``evaluate_drive``."""
    from api.cli.main import main
    from geoservice.kitti.drive import open_drive
    from learn.checkpoint import Checkpoint, ModelSpec, save_checkpoint
    from learn.config import load_config
    from learn.evaluation.classical import ClassicalPredictor
    from learn.evaluation.evaluate import evaluate_drive

    cfg = load_config(None, ["data.height=64", "data.width=192"])
    spec = ModelSpec.of(cfg)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, Checkpoint(spec, cfg.model_dump(), spec.build().state_dict()))
    drive = open_drive(next((real_excerpt(3) / "kitti_raw").glob("*/*_sync")))
    args = ["evaluate", "--checkpoint", str(ckpt), "--drive", str(drive.path), "--gt", "velodyne", "-q"]
    capsys.readouterr()
    assert main([*args, "--json"]) == 0
    classical = json.loads(capsys.readouterr().out)["classical"]
    rings = ClassicalPredictor("rings", spec.beams)
    assert set(classical) == {rings.label, ClassicalPredictor("nearest", spec.beams).label,
                              ClassicalPredictor("ground", spec.beams).label}
    want = evaluate_drive(rings, drive, sorted(drive.scan_frames), "velodyne").metric
    assert classical[rings.label]["abs_rel"] == pytest.approx(want.abs_rel, rel=1e-12)
    assert classical[rings.label]["count"] == len(drive.scan_frames) == 3
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "classical (no learning), metric" in table and rings.label in table
    assert main([*args, "--no-classical"]) == 0
    assert "classical" not in capsys.readouterr().out


def test_the_service_answers_model_classical_without_a_checkpoint(real_drive) -> None:
    """``POST /v1/depth?model=classical`` on a server with no network: the ring interpolation of the
    uploaded scan (to the PNG's 1/256 m); refused without a scan (422), and the default model without a
    checkpoint is 503."""
    import httpx

    from api.client.in_process import image_upload, lidar_uploads, serve_in_background
    from api.service.settings import Settings
    from geoservice.depth.completion import complete
    from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
    from geoservice.kitti.depth_png import decode_depth_png

    frame = 10
    image, lidar = image_upload(real_drive, frame), lidar_uploads(real_drive, frame)
    with serve_in_background(Settings(compute_threads=2)) as url, httpx.Client(base_url=url, timeout=60) as client:
        models = client.get("/v1/models").json()["models"]
        r = client.post("/v1/depth", params={"model": "classical"}, files={"image": image, **lidar})
        stats = client.post("/v1/depth", params={"model": "classical", "format": "json"},
                            files={"image": image, **lidar})
        no_scan = client.post("/v1/depth", params={"model": "classical"}, files={"image": image})
        no_model = client.post("/v1/depth", files={"image": image, **lidar})
    assert [m["name"] for m in models] == ["classical"] and models[0]["needs_lidar"]
    assert r.status_code == 200, r.text
    want = complete(frame_sparse_depth(real_drive, frame, SparsifyParams(beams=4))[0], "ground")
    assert np.abs(decode_depth_png(r.content) - want).max() <= 0.5 / 256 + 1e-6
    assert stats.status_code == 200 and stats.json()["model"]["name"] == "classical"
    # Near its own LiDAR pixels, not exact: the rings pass at sub-pixel rows (measured 0.75 %).
    assert stats.json()["lidar_pixels"] > 0 and stats.json()["lidar_abs_rel"] < 0.02
    assert no_scan.status_code == 422 and "scan" in no_scan.json()["detail"]
    assert no_model.status_code == 503 and "model=classical" in no_model.json()["detail"]
