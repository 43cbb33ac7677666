"""Calibration values against the KITTI files, and clear errors on bad calibration."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from geoservice.errors import DataError
from geoservice.kitti.calibration import load_calibration, load_raw_calibration, parse_odometry_calibration


def _read(path):
    out = {}
    for line in path.read_text().splitlines():
        k, _, v = line.partition(":")
        with contextlib.suppress(ValueError):
            out[k] = np.array([float(x) for x in v.split()])
    return out


def test_raw_calibration_matches_the_files(data_root):
    date = data_root / "kitti_raw" / "2011_09_26"
    cam, velo, imu = (_read(date / f) for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt",
                                                "calib_imu_to_velo.txt"))
    calib = load_raw_calibration(date)
    P2 = cam["P_rect_02"].reshape(3, 4)
    np.testing.assert_array_equal(calib.K, P2[:, :3])
    assert calib.K[0, 0] == 721.5377 and calib.K[0, 2] == 609.5593 and calib.K[1, 2] == 172.854
    # K is the rectified matrix, not the camera matrix before rectification
    assert not np.allclose(calib.K, cam["K_02"].reshape(3, 3))
    assert calib.image_size == (1242, 375)
    # velodyne -> image through the whole chain: x ~ P_rect_02 R_rect_00 T_velo_to_cam X
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    Tv = np.eye(4)
    Tv[:3, :3], Tv[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    X = np.array([[12.0, -1.5, -0.8, 1.0], [30.0, 4.0, 1.0, 1.0], [7.0, 0.3, -1.6, 1.0]])
    ref = (P2 @ R_rect @ Tv @ X.T).T
    ref = ref[:, :2] / ref[:, 2:]
    Xc = (calib.T_cam_velo @ X.T).T
    mine = (calib.K @ Xc[:, :3].T).T
    np.testing.assert_allclose(mine[:, :2] / mine[:, 2:], ref, atol=1e-9)
    # the colour camera's baseline: P2[:, 3] = K t
    np.testing.assert_allclose(calib.K @ calib.T_cam_cam0[:3, 3], P2[:, 3], atol=1e-9)
    np.testing.assert_allclose(calib.T_velo_imu[:3, :3], imu["R"].reshape(3, 3))
    np.testing.assert_allclose(calib.T_velo_imu[:3, 3], imu["T"])


def test_load_calibration_accepts_every_form(data_root, synth_odometry):
    date = data_root / "kitti_raw" / "2011_09_26"
    a = load_calibration(date)
    b = load_calibration(date / "calib_cam_to_cam.txt")
    np.testing.assert_array_equal(a.T_cam_velo, b.T_cam_velo)
    c = load_calibration(synth_odometry.path / "calib.txt")
    d = load_calibration(synth_odometry.path)
    np.testing.assert_array_equal(c.K, d.K)


def test_odometry_calibration_equals_the_raw_one_of_the_same_rig(synth_drive, synth_odometry):
    raw, odo = synth_drive.calibration, synth_odometry.calibration
    np.testing.assert_allclose(odo.K, raw.K, atol=1e-9)
    np.testing.assert_allclose(odo.T_cam_velo, raw.T_cam_velo, atol=1e-9)
    assert odo.image_size == raw.image_size  # from the first image: calib.txt has no size
    assert odo.T_velo_imu is None and raw.T_velo_imu is not None


def _write_date(tmp_path, data_root, cam_text=None, velo_text=None):
    src = data_root / "kitti_raw" / "2011_09_26"
    (tmp_path / "calib_cam_to_cam.txt").write_text(cam_text if cam_text is not None
                                                   else (src / "calib_cam_to_cam.txt").read_text())
    if velo_text is not False:
        (tmp_path / "calib_velo_to_cam.txt").write_text(velo_text if velo_text is not None
                                                        else (src / "calib_velo_to_cam.txt").read_text())
    return tmp_path


@pytest.mark.parametrize("edit, problem", [
    (lambda t: t.replace("P_rect_02:", "P_rect_99:"), "missing P_rect_02"),
    (lambda t: t.replace("P_rect_02: 7.215377e+02", "P_rect_02:"), "P_rect_02 has 11 values"),
    (lambda t: t.replace("R_rect_00: 9.999239e-01", "R_rect_00: 1.999239e+00"), "R_rect_00 is not a rotation"),
    (lambda t: t.replace("S_rect_02: 1.242000e+03", "S_rect_02: abc"), "not a number"),
    (lambda t: t + "garbage line without colon\n", "is not 'key: values'"),
])
def test_malformed_camera_calibration_names_file_and_problem(tmp_path, data_root, edit, problem):
    src = (data_root / "kitti_raw" / "2011_09_26" / "calib_cam_to_cam.txt").read_text()
    d = _write_date(tmp_path, data_root, cam_text=edit(src))
    with pytest.raises(DataError) as err:
        load_raw_calibration(d)
    assert str(d / "calib_cam_to_cam.txt") in str(err.value)
    assert problem in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_velodyne_calibration(tmp_path, data_root):
    d = _write_date(tmp_path, data_root, velo_text=False)
    with pytest.raises(DataError, match=r"calib_velo_to_cam.txt: velodyne-to-camera calibration file not found"):
        load_raw_calibration(d)


def test_velodyne_translation_out_of_range(tmp_path, data_root):
    d = _write_date(tmp_path, data_root, velo_text="R: 1 0 0 0 1 0 0 0 1\nT: 0 0 250\n")
    with pytest.raises(DataError, match=r"T is 250\.0 m long"):
        load_raw_calibration(d)


def test_odometry_calibration_checks_tr():
    text = "P2: 700 0 600 40 0 700 170 0 0 0 1 0\nTr: 2 0 0 0 0 1 0 0 0 0 1 0\n"
    with pytest.raises(DataError, match="Tr is not a rigid transform"):
        parse_odometry_calibration(text, "calib.txt")
    with pytest.raises(DataError, match="missing Tr"):
        parse_odometry_calibration("P2: 700 0 600 40 0 700 170 0 0 0 1 0\n", "calib.txt")


def test_an_image_of_another_size_than_the_calibration_is_named(real_drive):
    calib = real_drive.calibration
    assert calib.image_size == (1242, 375)
    calib.check_image_size((1242, 375), "x.png")
    with pytest.raises(DataError, match=r"^x\.png: image is 1240x376 but the calibration is for 1242x375$"):
        calib.check_image_size((1240, 376), "x.png")
    # A calibration that does not say its size checks nothing.
    calib.with_image_size((1, 1)).check_image_size((1, 1), "x.png")
    unsized = type(calib)(calib.K, calib.P, calib.T_cam_velo, calib.T_cam_cam0)
    unsized.check_image_size((640, 480), "x.png")
