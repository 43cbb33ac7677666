"""What a training sample costs to make once and nothing after: each frame decoded and resized to the
training size, and its N-beam LiDAR returns, kept on disk for every DataLoader worker and epoch.

A KITTI sample decodes three 1242x375 PNGs and projects a scan (~76 ms in one process); read back
from this cache it costs a few small file reads. Files are written atomically, so concurrent workers
(and DDP processes) can fill the same cache, and a killed run leaves only whole entries. An entry
that cannot be read back is made again.

Layout under the cache root, per drive (``date/drive`` or ``sequences/NN``):
``image_<W>x<H>/<frame>.npy`` ((H, W, 3) uint8 RGB) and ``lidar_<key>/<frame>.npz`` (the kept
returns' sub-pixel ``uv`` (M, 2) float64 in the full-size image, ``z`` (M,) float32 metres and ``rings``
(M,) their ring ids), where ``key`` names the sparsification parameters; with accumulated LiDAR
targets or input, ``accumulated_<key>/<frame>.npz`` (``uv``, ``z``, ``rings`` and ``source`` frames of
the frame's returns with its window's).
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geoservice.depth.accumulated_depth import AccumulateParams
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.fileio import atomic_write_bytes
from geoservice.kitti.drive import Drive
from learn.data.resize import resize_image

# The arrays of an accumulated entry (a target needs the first two; the causal input all four).
ACCUMULATED = ("uv", "z", "rings", "source")


def sparsify_key(params: SparsifyParams) -> str:
    """A folder name that changes whenever the returns a frame gives would change."""
    rings = "all" if params.rings is None else "-".join(str(r) for r in params.rings)
    return f"b{params.beams}_r{rings}_m{int(params.motion_compensation)}"


def accumulated_key(sparsify: SparsifyParams, params: AccumulateParams, poses: dict[int, np.ndarray]) -> str:
    """A folder name that changes whenever a frame's accumulated returns would: the sparsification, the
    window, the filters and a digest of the poses (T_world_cam per frame) they are moved with."""
    digest = hashlib.sha1(b"".join(np.asarray(poses[f]).tobytes() for f in sorted(poses))).hexdigest()[:10]
    window = params.window
    return f"{sparsify_key(sparsify)}_{window.before}-{window.after}_{'-'.join(params.filters)}_{digest}"


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_or_make(path: Path, names: tuple[str, ...], make: Callable[[], tuple[np.ndarray, ...]],
                  wanted: tuple[str, ...] | None = None) -> tuple[np.ndarray, ...]:
    """The arrays ``wanted`` (default all ``names``) of the .npz entry at ``path``, or, when it is
    missing, unreadable or lacks one of them (an entry of an older cache), those of the arrays
    ``names`` that ``make()`` returns, all of them written there atomically."""
    wanted = wanted or names
    try:
        with np.load(path, allow_pickle=False) as f:
            return tuple(f[n] for n in wanted)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        pass
    arrays = dict(zip(names, make(), strict=True))
    atomic_write_bytes(path, _npz_bytes(**arrays), durable=False)
    return tuple(arrays[n] for n in wanted)


class FrameCache:
    """Resized images and LiDAR returns of frames, under ``root``. ``size``: (width, height), px."""

    def __init__(self, root: str | Path, size: tuple[int, int], sparsify: SparsifyParams) -> None:
        self.root = Path(root)
        self.size = (int(size[0]), int(size[1]))
        self.sparsify = sparsify

    def image_path(self, drive: Drive, frame: int) -> Path:
        w, h = self.size
        return self.root / drive.name / f"image_{w}x{h}" / f"{frame:010d}.npy"

    def lidar_path(self, drive: Drive, frame: int) -> Path:
        return self.root / drive.name / f"lidar_{sparsify_key(self.sparsify)}" / f"{frame:010d}.npz"

    def image(self, drive: Drive, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB at the cache's size. DataError when the image on disk is not of the
        size its calibration says (checked when the entry is made)."""
        path = self.image_path(drive, frame)
        try:
            out = np.load(path, allow_pickle=False)
            if out.shape == (self.size[1], self.size[0], 3) and out.dtype == np.uint8:
                return out
        except (OSError, ValueError, EOFError):
            pass
        raw = drive.image(frame)
        h0, w0 = raw.shape[:2]
        drive.calibration.check_image_size((w0, h0), drive.image_path(frame))
        out = resize_image(raw, self.size)
        atomic_write_bytes(path, _npy_bytes(out), durable=False)
        return out

    def lidar(self, drive: Drive, frame: int, imu_poses: dict[int, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 2) float64 sub-pixel coordinates in the full-size image, (M,) float32 metres and (M,)
        ring ids of the frame's kept N-beam returns (as :func:`geoservice.depth.sparsify.frame_sparse_depth`
        gives them). An entry of an older cache, without the rings, is made again."""

        def make() -> tuple[np.ndarray, ...]:
            sd, _ = frame_sparse_depth(drive, frame, self.sparsify, imu_poses)
            return sd.uv, sd.z, sd.rings

        return _load_or_make(self.lidar_path(drive, frame), ("uv", "z", "rings"), make)

    def accumulated(self, drive: Drive, frame: int, key: str,
                    make: Callable[[], tuple[np.ndarray, ...]], wanted: tuple[str, ...] = ACCUMULATED
                    ) -> tuple[np.ndarray, ...]:
        """The arrays ``wanted`` of :data:`ACCUMULATED` (the (M, 2) sub-pixel coordinates in the full-size
        image, (M,) metres, (M,) rings, (M,) source frames) of the frame's accumulated returns, kept under
        ``accumulated_<key>/`` (``key``: the window, the filters and the poses they were moved with);
        ``make()`` computes all of them on a miss (and where an entry of an older cache lacks one)."""
        path = self.root / drive.name / f"accumulated_{key}" / f"{frame:010d}.npz"
        return _load_or_make(path, ACCUMULATED, make, wanted)
