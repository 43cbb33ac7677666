"""The Drive abstraction over KITTI raw, KITTI odometry and partial drives."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from geoservice.errors import DataError
from geoservice.kitti.drive import open_drive
from geoservice.poses.evaluation import reference_poses


def test_real_raw_drive(real_drive, data_root):
    assert real_drive.layout == "raw"
    assert real_drive.name == "2011_09_26/2011_09_26_drive_0009_sync"
    assert real_drive.frames == list(range(51))
    assert len(real_drive.timestamps()) == 51 and len(real_drive.oxts()) == 51
    img = real_drive.image(0)
    assert img.shape == (375, 1242, 3) and img.dtype == np.uint8
    assert real_drive.ground_truth_poses() is None
    ref = reference_poses(real_drive)
    assert ref.name == "oxts" and len(ref.poses) == 51
    # the kitti_raw root holds exactly one drive: it opens too
    assert open_drive(data_root / "kitti_raw").path == real_drive.path


def _partial_copy(real_drive, tmp_path, frames, with_oxts=True, with_images=True):
    date = tmp_path / "2011_09_26"
    drive = date / real_drive.path.name
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        date.mkdir(parents=True, exist_ok=True)
        shutil.copy(real_drive.path.parent / name, date / name)
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    for f in frames:
        shutil.copy(real_drive.scan_path(f), drive / "velodyne_points" / "data")
    if with_images:
        (drive / "image_02" / "data").mkdir(parents=True)
        for f in frames:
            shutil.copy(real_drive.image_path(f), drive / "image_02" / "data")
        shutil.copy(real_drive.path / "image_02" / "timestamps.txt", drive / "image_02")
    if with_oxts:
        (drive / "oxts" / "data").mkdir(parents=True)
        for f in frames:
            shutil.copy(real_drive.path / "oxts" / "data" / f"{f:010d}.txt", drive / "oxts" / "data")
    return drive


def test_excerpt_with_fewer_frames_than_timestamps(real_drive, tmp_path):
    d = open_drive(_partial_copy(real_drive, tmp_path, [7, 8, 9, 20]))
    assert d.frames == [7, 8, 9, 20]
    ts = d.timestamps()
    assert len(ts) == 51  # the file lists all; frames index into it
    assert ts[20] == real_drive.timestamps()[20]
    assert list(d.oxts().frames) == [7, 8, 9, 20]


def test_paired_frames_are_those_with_both_an_image_and_a_scan(real_drive, tmp_path):
    path = _partial_copy(real_drive, tmp_path, [7, 8, 9, 20], with_oxts=False)
    (path / "image_02" / "data" / "0000000008.png").unlink()
    (path / "velodyne_points" / "data" / "0000000020.bin").unlink()
    d = open_drive(path)
    assert d.frames == [7, 8, 9, 20] and d.image_frames == [7, 9, 20] and d.scan_frames == [7, 8, 9]
    assert d.paired_frames == [7, 9]


def test_scans_only_drive_needs_no_timestamps_or_oxts(real_drive, tmp_path):
    d = open_drive(_partial_copy(real_drive, tmp_path, [0, 1], with_oxts=False, with_images=False))
    assert d.timestamps() is None and d.oxts() is None and d.image_frames == []
    assert d.calibration.image_size == (1242, 375)
    assert d.scan(1).num_rings == 64


def test_open_drive_errors(tmp_path):
    with pytest.raises(DataError, match="drive folder not found"):
        open_drive(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="not a KITTI raw drive"):
        open_drive(tmp_path / "empty")


def test_missing_calibration_is_named(real_drive, tmp_path):
    drive = _partial_copy(real_drive, tmp_path, [0])
    (drive.parent / "calib_cam_to_cam.txt").unlink()
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt: camera calibration file not found"):
        _ = open_drive(drive).calibration


def test_corrupt_image_is_named(real_drive, tmp_path):
    drive = _partial_copy(real_drive, tmp_path, [0, 1])
    p = drive / "image_02" / "data" / "0000000001.png"
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(DataError) as err:
        open_drive(drive).image(1)
    assert str(p) in str(err.value) and "not a decodable image" in str(err.value)


def test_odometry_sequence_reads_like_the_raw_drive(synth_drive, synth_odometry):
    assert synth_odometry.layout == "odometry" and synth_odometry.name == "sequences/01"
    assert synth_odometry.frames == synth_drive.frames == list(range(6))
    ts = synth_odometry.timestamps()
    assert ts[0] == 0.0 and ts[5] == pytest.approx(0.5)
    for f in (0, 5):
        np.testing.assert_array_equal(synth_odometry.image(f), synth_drive.image(f))
        np.testing.assert_array_equal(synth_odometry.scan(f).points, synth_drive.scan(f).points)
        np.testing.assert_array_equal(synth_odometry.depth_gt(f), synth_drive.depth_gt(f))
    a, b = synth_drive.ground_truth_poses(), synth_odometry.ground_truth_poses()
    for f in a:
        np.testing.assert_allclose(a[f], b[f], atol=1e-6)
    assert synth_odometry.oxts() is None
    assert reference_poses(synth_odometry).name == "ground truth"


def test_an_image_as_a_npy_of_its_pixels_decodes_to_the_same_pixels(real_drive):
    import io

    from geoservice.fileio import decode_image, image_header_size

    rgb = real_drive.image(10)
    buf = io.BytesIO()
    np.save(buf, rgb, allow_pickle=False)
    data = buf.getvalue()
    assert image_header_size(data, "x") == (1242, 375)
    assert np.array_equal(decode_image(data, "x"), rgb)
    png = real_drive.image_path(10).read_bytes()
    # Grey from the pixels is OpenCV's RGB -> grey, a PNG's is its decoder's: the same to one level.
    diff = decode_image(data, "x", grey=True).astype(int) - decode_image(png, "x", grey=True)
    assert np.abs(diff).max() <= 1 and np.mean(diff != 0) < 0.5
    with pytest.raises(DataError, match="truncated or damaged"):
        decode_image(data[:5000], "x")
    grey = io.BytesIO()
    np.save(grey, rgb[..., 0], allow_pickle=False)
    with pytest.raises(DataError, match="colour image is needed"):
        decode_image(grey.getvalue(), "x")
