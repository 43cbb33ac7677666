"""Accumulated LiDAR on the real drive, end to end: ``sparsify --accumulate``, ``complete --accumulate``,
``evaluate --accumulate``, the service's ``GET /v1/depth``, and bad input answered with one line and
nothing written."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest

from api.cli.main import main
from api.client.in_process import serve_in_background
from api.service.settings import Settings
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import (
    AccumulateParams,
    accumulated_map,
    accumulated_returns,
    complete_accumulated,
)
from geoservice.depth.sparsify import SparsifyParams
from geoservice.kitti.depth_png import depth_to_uint16, read_depth_png, uint16_to_depth
from geoservice.poses.cache import PoseCache
from geoservice.poses.drive_poses import cache_trajectory
from learn.data.ground_truth import find_ground_truth
from learn.evaluation.metrics import MetricsAccumulator

NAME = "2011_09_26/2011_09_26_drive_0009_sync"
SPARSIFY = SparsifyParams(beams=4)


def png_of(depth: np.ndarray) -> np.ndarray:
    """What a depth PNG holds of ``depth``: metres to 1/256."""
    return uint16_to_depth(depth_to_uint16(depth))


@pytest.fixture(scope="module")
def trajectory(real_drive, real_pose_cache):
    with PoseCache(real_pose_cache) as cache:
        return cache_trajectory(cache, real_drive)


def test_sparsify_and_complete_accumulate_write_what_the_library_computes(real_drive, real_drive_path,
                                                                           real_pose_cache, trajectory, tmp_path,
                                                                           capsys) -> None:
    out = tmp_path / "sparse"
    assert main(["sparsify", "--drive", str(real_drive_path), "--beams", "4", "--accumulate", "5:5",
                 "--pose-cache", str(real_pose_cache), "--out", str(out), "-q"]) == 0
    assert "1210 -> " in capsys.readouterr().out      # the mean pixels of frame t alone, then accumulated
    acc = accumulated_returns(real_drive, 25, trajectory, AccumulateParams(Window(5, 5)), SPARSIFY)
    size = real_drive.calibration.image_size
    np.testing.assert_array_equal(read_depth_png(out / "0000000025.png"), png_of(accumulated_map(acc.returns, size)))
    assert acc.frames == [25, 20, 21, 22, 23, 24, 26, 27, 28, 29, 30]
    # Clipped at the drive's start: frame 2 has 2 frames before it.
    acc2 = accumulated_returns(real_drive, 2, trajectory, AccumulateParams(Window(5, 5)), SPARSIFY)
    assert acc2.frames == [2, 0, 1, 3, 4, 5, 6, 7]

    done = tmp_path / "complete"
    assert main(["complete", "--drive", str(real_drive_path), "--accumulate", "5", "--pose-cache",
                 str(real_pose_cache), "--out", str(done), "-q"]) == 0
    causal = accumulated_returns(real_drive, 25, trajectory, AccumulateParams.for_completion(Window(5, 0)), SPARSIFY)
    assert set(causal.frames) == set(range(20, 26))
    want = complete_accumulated(causal.returns, size, "ground", real_drive.calibration.K)
    np.testing.assert_array_equal(read_depth_png(done / "0000000025.png"), png_of(want))


def test_a_pose_cache_is_built_when_none_is_given(real_excerpt, tmp_path) -> None:
    drive = real_excerpt(8)
    out = tmp_path / "acc"
    assert main(["sparsify", "--drive", str(drive / "kitti_raw" / NAME), "--accumulate", "2:2", "--out", str(out),
                 "-q"]) == 0
    assert (out / "poses.sqlite").exists() and len(list(out.glob("*.png"))) == 8


@pytest.mark.parametrize(("window", "message"), [
    ("-1", "negative side"), ("3:x", "whole numbers"), ("30:30", "longer than the drive (51 scans)")])
def test_bad_windows_are_one_line_errors_and_nothing_is_written(real_drive_path, real_pose_cache, tmp_path, capsys,
                                                                window, message) -> None:
    out = tmp_path / "never"
    assert main(["complete", "--drive", str(real_drive_path), "--accumulate", window, "--pose-cache",
                 str(real_pose_cache), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and not out.exists()


def test_frames_without_a_pose_are_refused(real_excerpt, real_drive_path, tmp_path, capsys) -> None:
    # The pose cache of the drive's first 8 frames, read for the whole drive (51 frames).
    small = real_excerpt(8)
    cache = tmp_path / "small.sqlite"
    assert main(["poses", "build", "--drive", str(small / "kitti_raw" / NAME), "--cache", str(cache), "-q"]) == 0
    out = tmp_path / "never"
    assert main(["sparsify", "--drive", str(real_drive_path), "--accumulate", "2:2", "--pose-cache", str(cache),
                 "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert "43 frames" in err and "have no pose (first 8)" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert main(["sparsify", "--drive", str(real_drive_path), "--pose-cache", str(cache), "--out", str(out)]) == 2
    assert "--pose-cache is read only with --accumulate" in capsys.readouterr().err


def test_evaluate_prints_the_accumulated_classical_row_beside_the_single_frame_ones(
        trained_checkpoint, data_root, real_drive, real_pose_cache, trajectory, tmp_path, capsys) -> None:
    # Frames of a split: the first has fewer than 5 frames before it, the others their whole window.
    frames = [2, 17, 33, 50]
    split = tmp_path / "split.txt"
    split.write_text("".join(f"{NAME}/image_02/data/{f:010d}.png\n" for f in frames))
    assert main(["evaluate", "--checkpoint", str(trained_checkpoint), "--kitti-root", str(data_root / "kitti_raw"),
                 "--split", str(split), "--accumulate", "5", "--pose-cache", str(real_pose_cache), "--json",
                 "-q"]) == 0
    rows = json.loads(capsys.readouterr().out)["classical"]
    label = "ground completion of the 4 beams with those of 5:0 frames before, filtered"
    assert {"ring interpolation of the 4 beams, ground plane below", label} <= set(rows)
    assert rows[label]["count"] == len(frames)
    # The same frames, the same ground truth: the accumulated row is the library's completion scored.
    m = MetricsAccumulator(rescale=False)
    size = real_drive.calibration.image_size
    for f in frames:
        acc = accumulated_returns(real_drive, f, trajectory, AccumulateParams.for_completion(Window(5, 0)), SPARSIFY)
        m.update(complete_accumulated(acc.returns, size, "ground", real_drive.calibration.K),
                 find_ground_truth(real_drive, f, "auto")[0])
    assert rows[label]["abs_rel"] == pytest.approx(m.result().abs_rel, rel=1e-12)


def test_the_service_completes_a_pose_cache_frame_with_its_past_scans(data_root, real_drive, real_pose_cache,
                                                                      trajectory) -> None:
    settings = Settings(data_root=data_root, pose_cache=real_pose_cache, job_workers=1)
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=120) as c:
        r = c.get("/v1/depth", params={"drive": NAME, "frame": 25, "accumulate": 5, "format": "npy"})
        assert r.status_code == 200, r.text
        got = np.load(io.BytesIO(r.content))
        acc = accumulated_returns(real_drive, 25, trajectory, AccumulateParams.for_completion(Window(5, 0)), SPARSIFY)
        np.testing.assert_array_equal(got, complete_accumulated(acc.returns, real_drive.calibration.image_size,
                                                                "ground", real_drive.calibration.K))
        info = c.get("/v1/depth", params={"drive": NAME, "frame": 25, "format": "json"}).json()["model"]
        assert info["accumulate"] == "5:0" and info["window_frames"] == [25, 20, 21, 22, 23, 24]
        for params, status, text in [({"drive": NAME, "frame": 99}, 404, "has no scan 99"),
                                     ({"drive": "2011_09_26/nope", "frame": 1}, 404, "not found"),
                                     ({"drive": NAME, "frame": 3, "accumulate": -1}, 422, "accumulate"),
                                     ({"drive": NAME, "frame": 3, "accumulate": 21}, 422, "accumulate")]:
            r = c.get("/v1/depth", params=params)
            assert r.status_code == status and text in r.json()["detail"], (params, r.text)
