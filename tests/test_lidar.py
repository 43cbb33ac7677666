"""LiDAR loading, ring recovery, beam selection, motion compensation; on real and synthetic scans."""

from __future__ import annotations

import numpy as np
import pytest

from geoservice.depth.lidar import motion_compensate, official_rings, select_rings, sweep_motion
from geoservice.errors import DataError
from geoservice.geometry.projection import sparse_depth
from geoservice.geometry.se3 import make_T, rot_z
from geoservice.kitti.scan import azimuth_deg, load_scan, parse_scan, ring_ids


def test_all_real_scans_have_64_rings_and_4_beams_leave_3_in_image(real_drive):
    calib = real_drive.calibration
    assert len(real_drive.scan_frames) == 51
    for f in real_drive.scan_frames:
        scan = real_drive.scan(f)
        assert scan.num_rings == 64, f
        keep = select_rings(scan, beams=4)
        assert sorted(np.unique(scan.rings[keep]).tolist()) == [8, 24, 40, 56]
        sd = sparse_depth(scan.xyz[keep], calib.T_cam_velo, calib.K, calib.image_size)
        in_image = np.unique(scan.rings[keep][sd.index])
        assert len(in_image) == 3, f
        assert 56 not in in_image  # the lowest kept beam passes below the camera's view


def test_sparse_depth_uses_the_rectified_intrinsics(real_drive, data_root):
    calib = real_drive.calibration
    scan = real_drive.scan(0)
    sd = sparse_depth(scan.xyz, calib.T_cam_velo, calib.K, calib.image_size)
    # Reproject kept points with P_rect_02 from the file, through R_rect_00 and velo_to_cam.
    lines = dict(line.split(":", 1) for line in (data_root / "kitti_raw/2011_09_26/calib_cam_to_cam.txt")
                 .read_text().splitlines())
    P2 = np.array(lines["P_rect_02"].split(), float).reshape(3, 4)
    np.testing.assert_array_equal(calib.K, P2[:, :3])
    X = np.c_[scan.xyz[sd.index].astype(np.float64), np.ones(len(sd.index))]
    T0 = np.linalg.inv(calib.T_cam_cam0) @ calib.T_cam_velo  # velodyne -> rectified cam0
    x = (P2 @ T0 @ X.T).T
    np.testing.assert_allclose(sd.uv, x[:, :2] / x[:, 2:], atol=1e-6)
    assert sd.in_image > 15000 and (sd.depth > 0).sum() == len(sd.index)


def test_official_ring_choice_generalises():
    assert official_rings(64, 4) == [56, 40, 24, 8]
    assert official_rings(64, 8) == [60, 52, 44, 36, 28, 20, 12, 4]
    assert len(official_rings(64, 16)) == 16 and len(set(official_rings(64, 32))) == 32
    assert official_rings(64, 64) == list(range(64))
    with pytest.raises(ValueError, match="not a multiple"):
        official_rings(63, 4)


def test_ring_ids_follow_the_azimuth_wrap():
    # three beams of counter-clockwise sweeps starting near 0 degrees
    az = np.radians(np.concatenate([np.linspace(1, 359, 50)] * 3))
    pts = np.c_[np.cos(az), np.sin(az), np.zeros_like(az)] * 10
    assert ring_ids(pts).tolist() == [0] * 50 + [1] * 50 + [2] * 50
    assert ring_ids(np.zeros((0, 3))).size == 0


def _scan_bytes(points: np.ndarray) -> bytes:
    return np.asarray(points, dtype=np.float32).tobytes()


def test_truncated_scan_is_refused(tmp_path, real_drive):
    data = real_drive.scan_path(0).read_bytes()
    p = tmp_path / "0000000000.bin"
    p.write_bytes(data[:-7])
    with pytest.raises(DataError) as err:
        load_scan(p)
    msg = str(err.value)
    assert msg.startswith(str(p)) and "not a multiple of 16" in msg and "\n" not in msg


def test_empty_and_missing_scans(tmp_path):
    p = tmp_path / "empty.bin"
    p.write_bytes(b"")
    with pytest.raises(DataError, match=r"empty\.bin: empty scan"):
        load_scan(p)
    nan = tmp_path / "nan.bin"
    nan.write_bytes(_scan_bytes(np.full((10, 4), np.nan)))
    with pytest.raises(DataError, match="all 10 points are non-finite"):
        load_scan(nan)
    with pytest.raises(DataError, match="scan file not found"):
        load_scan(tmp_path / "missing.bin")


def test_non_finite_points_are_dropped_and_counted(real_drive):
    pts = np.fromfile(real_drive.scan_path(3), dtype=np.float32).reshape(-1, 4).copy()
    pts[[10, 500, 70000], 0] = np.nan
    pts[1234, 3] = np.inf
    scan = parse_scan(_scan_bytes(pts), "x.bin")
    assert scan.dropped_nonfinite == 4
    assert len(scan.points) == len(pts) - 4
    assert np.isfinite(scan.points).all()
    assert scan.num_rings == 64


def test_random_bytes_are_not_a_sweep():
    rng = np.random.default_rng(0)
    with pytest.raises(DataError, match="not a LiDAR sweep"):
        parse_scan(rng.integers(0, 255, 16 * 5000, dtype=np.uint8).tobytes(), "junk.bin")


def test_motion_compensation_matches_a_per_point_transcription(real_drive):
    scan = real_drive.scan(10)
    calib = real_drive.calibration
    motion = sweep_motion(real_drive.oxts().imu_poses(), 10, calib.T_velo_imu)
    keep = select_rings(scan, beams=4)
    pts = scan.points[keep][::7]
    fast = motion_compensate(pts, motion)
    yaw = np.arctan2(motion[1, 0], motion[0, 0])
    for p, q in zip(pts, fast, strict=True):
        s = (np.degrees(np.arctan2(float(p[1]), float(p[0]))) % 360.0) / 360.0
        M = make_T(rot_z(s * yaw), s * motion[:3, 3])
        np.testing.assert_allclose(q, (M @ np.r_[p[:3].astype(float), 1.0])[:3], atol=2e-5)


def test_motion_compensation_undoes_a_known_sweep_motion():
    # The sensor turns by 3 degrees and moves 1 m forward during the sweep; a static wall of points.
    rng = np.random.default_rng(1)
    motion = make_T(rot_z(np.radians(3.0)), [1.0, 0.2, 0.0])
    az = np.sort(rng.uniform(0, 360, 2000))
    r = rng.uniform(5, 40, az.size)
    measured = np.c_[r * np.cos(np.radians(az)), r * np.sin(np.radians(az)), rng.uniform(-2, 2, az.size)]
    s = azimuth_deg(measured) / 360.0
    truth = np.stack([(make_T(rot_z(si * np.radians(3.0)), si * np.array([1.0, 0.2, 0.0])) @ np.r_[m, 1.0])[:3]
                      for si, m in zip(s, measured, strict=True)])
    np.testing.assert_allclose(motion_compensate(measured, motion), truth, atol=1e-4)


def test_last_frame_uses_the_previous_motion(real_drive):
    poses = real_drive.oxts().imu_poses()
    calib = real_drive.calibration
    last = max(poses)
    m_last = sweep_motion(poses, last, calib.T_velo_imu)
    m_prev = sweep_motion(poses, last - 1, calib.T_velo_imu)
    np.testing.assert_array_equal(m_last, m_prev)
    assert 0.5 < np.linalg.norm(m_last[:3, 3]) < 2.0
