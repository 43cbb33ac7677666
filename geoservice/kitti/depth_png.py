"""KITTI depth PNGs: uint16, depth in metres x 256, 0 = no depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes, read_file_bytes

DEPTH_SCALE = 256.0
MAX_DEPTH_M = 65535 / DEPTH_SCALE


def depth_to_uint16(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres (0 or non-finite = none) -> (H, W) uint16 KITTI values.

    Valid depths round to the nearest 1/256 m, at least 1 (so a tiny depth never becomes "none")
    and at most 65535 (255.996 m).
    """
    depth = np.asarray(depth)
    if not np.issubdtype(depth.dtype, np.floating):
        depth = depth.astype(np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth map must be (H, W), got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    # x 256 is exact in the map's own precision, so float32 maps need no float64 copy (4x faster).
    with np.errstate(invalid="ignore"):
        scaled = np.clip(np.rint(depth * depth.dtype.type(DEPTH_SCALE)), 1, 65535)
    return np.where(valid, scaled, 0).astype(np.uint16)


def uint16_to_depth(values: np.ndarray) -> np.ndarray:
    """(H, W) uint16 KITTI values -> (H, W) float32 metres, 0 = none."""
    return values.astype(np.float32) / np.float32(DEPTH_SCALE)


# Uncompressed PNG (no filter, zlib level 0): 1 ms against 8 ms for a 1242x375 map, 0.9 against 0.65 MB.
FAST_PNG = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE, cv2.IMWRITE_PNG_COMPRESSION, 0]
# Sparse maps: no row filters, zlib level 1. On rows that are mostly zeros OpenCV's defaults (a row
# filter, a higher level) make streams that inflate slowly: a 4-beam KITTI map of 1242x375 is 7.7 KB
# and decodes in 5.2 ms with them, 8.2 KB and 1.4 ms without; a 64-beam map 79 KB in 5.6 ms, 60 KB in 2.7.
SPARSE_PNG = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE, cv2.IMWRITE_PNG_COMPRESSION, 1]
# Dense maps (a network's depth, a completion): the "up" row filter, zlib level 1. Such maps are smooth
# from row to row: on 1242x375 maps of the CPU recipe's network this is 240 KB, encoded in 8.9 ms and
# decoded in 3.8 ms, against 470 KB, 11.7 ms and 6.1 ms with OpenCV's defaults (docs/benchmarks.md#predict).
DENSE_PNG = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_COMPRESSION, 1]
# At most this fraction of valid pixels makes a map sparse.
SPARSE_FRACTION = 0.25


def encode_depth_png(depth: np.ndarray, fast: bool = False) -> bytes:
    """KITTI depth PNG bytes of (H, W) metres; ``fast``: uncompressed (answers on a fast link, where
    8 ms of compression costs more than the bytes it saves). A sparse map (at most a quarter of its
    pixels valid: a projected scan) is deflated without row filters, so that it decodes fast; a dense one
    with the "up" filter (:data:`DENSE_PNG`)."""
    values = depth_to_uint16(depth)
    if fast:
        params = FAST_PNG
    elif np.count_nonzero(values) <= SPARSE_FRACTION * values.size:
        params = SPARSE_PNG
    else:
        params = DENSE_PNG
    ok, buf = cv2.imencode(".png", values, params)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def decode_depth_png(data: bytes, name: str = "<upload>") -> np.ndarray:
    """(H, W) float32 metres from the bytes of a KITTI depth PNG."""
    arr = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED) if arr.size else None
    if img is None:
        raise DataError(name, "not a decodable PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DataError(name, f"not a KITTI depth PNG (expected 16-bit single channel, got {img.dtype} "
                              f"with {1 if img.ndim == 2 else img.shape[2]} channels)")
    return uint16_to_depth(img)


def read_depth_png(path: str | Path) -> np.ndarray:
    """(H, W) float32 metres from a KITTI depth PNG file, 0 = no depth."""
    return decode_depth_png(read_file_bytes(path, "depth PNG"), str(path))


def write_depth_png(path: str | Path, depth: np.ndarray) -> None:
    """Atomically write (H, W) metres as a KITTI depth PNG."""
    atomic_write_bytes(path, encode_depth_png(depth))
