"""OXTS records and poses, KITTI depth PNGs."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from geoservice.errors import DataError
from geoservice.fileio import encode_png
from geoservice.geometry.se3 import invert
from geoservice.kitti.depth_png import (
    decode_depth_png,
    depth_to_uint16,
    encode_depth_png,
    read_depth_png,
    write_depth_png,
)
from geoservice.kitti.oxts import (
    OXTS_FIELDS,
    latlon_to_mercator,
    mercator_scale,
    mercator_to_latlon,
    read_oxts_file,
)


def test_real_oxts_fields_and_poses(real_drive):
    ox = real_drive.oxts()
    assert len(OXTS_FIELDS) == 30 and ox.records.shape == (51, 30)
    assert ox.field("numsats")[0] == 7 and ox.field("lat")[0] == pytest.approx(49.009347760599)
    poses = ox.imu_poses()
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    steps = np.array([np.linalg.norm(poses[f + 1][:3, 3] - poses[f][:3, 3]) for f in range(50)])
    assert 1.0 < np.median(steps) < 1.15  # ~10.7 m/s at 10 Hz
    # forward velocity agrees with the displacement over the OXTS timestamps
    from geoservice.kitti.formats import parse_kitti_timestamp
    ts = [parse_kitti_timestamp(t) for t in (real_drive.path / "oxts" / "timestamps.txt").read_text().split("\n") if t]
    speed = steps / np.diff(ts)
    np.testing.assert_allclose(speed, ox.field("vf")[:-1], rtol=0.03)
    assert ox.velocity(3).shape == (3,)


def test_relative_motion_and_camera_poses(real_drive):
    ox = real_drive.oxts()
    calib = real_drive.calibration
    cams = ox.camera_poses(calib.T_cam_imu)
    T = ox.relative_motion(5, 6, calib.T_cam_imu)  # camera at 5 -> camera at 6
    np.testing.assert_allclose(T, invert(cams[6]) @ cams[5], atol=1e-6)
    # driving forward: camera z of frame 5's origin seen from frame 6 is about -1.07 m
    assert -1.2 < T[2, 3] < -0.9


def test_mercator_round_trip():
    lat, lon = np.array([49.0, 49.01, 48.99]), np.array([8.4, 8.41, 8.39])
    s = mercator_scale(49.0)
    mx, my = latlon_to_mercator(lat, lon, s)
    la, lo = mercator_to_latlon(mx, my, s)
    np.testing.assert_allclose(la, lat, atol=1e-12)
    np.testing.assert_allclose(lo, lon, atol=1e-12)


def test_bad_oxts_record(tmp_path):
    p = tmp_path / "0000000000.txt"
    p.write_text("1 2 3\n")
    with pytest.raises(DataError, match="has 3 values, expected 30"):
        read_oxts_file(p)
    p.write_text(" ".join(["x"] * 30))
    with pytest.raises(DataError, match="not a number"):
        read_oxts_file(p)


def test_depth_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 120.0, (37, 53)).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = 0.0
    d[0, 0] = np.nan
    p = tmp_path / "d.png"
    write_depth_png(p, d)
    back = read_depth_png(p)
    valid = np.isfinite(d) & (d > 0)
    assert np.all(back[~valid] == 0)
    assert np.abs(back[valid] - d[valid]).max() <= 1 / 512 + 1e-6
    # the file is the KITTI format itself: uint16, value = round(depth * 256)
    import cv2
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[1, 1] == (round(float(d[1, 1]) * 256) if valid[1, 1] else 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_kitti_values_are_rounded_metres_x_256_in_any_float_precision(dtype):
    rng = np.random.default_rng(1)
    d = rng.uniform(-5.0, 300.0, (41, 67)).astype(dtype)
    d[0, :4] = [np.nan, np.inf, -np.inf, 1e-9]
    d[1, :3] = [255.99, 256.5, 0.001]
    want = np.zeros(d.shape, np.uint16)   # written out: round(d x 256) clipped to 1..65535 where d > 0
    for idx, v in np.ndenumerate(d.astype(np.float64)):
        if np.isfinite(v) and v > 0:
            want[idx] = min(max(round(v * 256), 1), 65535)
    assert np.array_equal(depth_to_uint16(d), want)


def test_the_fast_depth_png_holds_the_same_values():
    d = np.random.default_rng(2).uniform(0.0, 90.0, (375, 1242)).astype(np.float32)
    fast, small = encode_depth_png(d, fast=True), encode_depth_png(d)
    assert np.array_equal(decode_depth_png(fast), decode_depth_png(small))
    assert len(fast) > len(small)   # stored, not deflated


def _png_row_filters(data: bytes) -> tuple[int, np.ndarray]:
    """(height, the filter type byte of every row) of a 16-bit grey PNG, read from its IDAT chunks."""
    pos, idat, height = 8, b"", 0
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"IHDR":
            height = struct.unpack(">I", data[pos + 12:pos + 16])[0]
        elif kind == b"IDAT":
            idat += data[pos + 8:pos + 8 + n]
        pos += 12 + n
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, -1)
    return height, rows[:, 0]


def test_sparse_depth_pngs_are_written_without_row_filters():
    rng = np.random.default_rng(3)
    sparse = np.zeros((375, 1242), np.float32)
    rows, cols = rng.integers(150, 375, 4000), rng.integers(0, 1242, 4000)
    sparse[rows, cols] = rng.uniform(2.0, 80.0, 4000)
    dense = rng.uniform(2.0, 80.0, (375, 1242)).astype(np.float32)
    data = encode_depth_png(sparse)
    height, filters = _png_row_filters(data)
    assert height == 375 and not filters.any()  # filter type 0 (none) on every row
    assert np.array_equal(decode_depth_png(data), decode_depth_png(encode_depth_png(sparse, fast=True)))
    assert len(data) < 0.1 * len(encode_depth_png(sparse, fast=True))  # still deflated
    assert _png_row_filters(encode_depth_png(dense))[1].any()  # a dense map keeps OpenCV's filters


def test_depth_png_refuses_other_images():
    with pytest.raises(DataError, match="not a KITTI depth PNG"):
        decode_depth_png(encode_png(np.zeros((4, 4, 3), np.uint8)), "x.png")
    with pytest.raises(DataError, match="not a decodable PNG"):
        decode_depth_png(b"garbage", "x.png")
