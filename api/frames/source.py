"""Frames to predict the depth of, one after the other: the frames of a drive, a folder of images, or a video.

Each source knows its frames' output names up front (a video: as many as its container says, which
may be approximate), decodes one frame at a time as it is iterated, and gives each frame's LiDAR scan
file where it has one: a drive its own ``velodyne_points``; a folder or a video the ``.bin`` files of
a scan folder, matched to images by file stem and to video frames by order.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import read_image
from geoservice.kitti.drive import Drive
from geoservice.types import Calibration

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Frame:
    """name: the output's file stem; image: (H, W, 3) uint8 RGB; scan: its velodyne .bin, or None."""

    name: str
    image: np.ndarray
    scan: Path | None


class FrameSource:
    """``names``: every frame's output stem, in order; iterating decodes the frames one by one;
    ``calibration``: the camera's (None where the source has none: give one for the LiDAR)."""

    names: list[str]
    calibration: Calibration | None = None
    has_scans: bool = False

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError


class DriveFrames(FrameSource):
    """The frames of a KITTI drive that have an image (``frames``: a subset of them, None: all)."""

    def __init__(self, drive: Drive, frames: Sequence[int] | None = None) -> None:
        self.drive = drive
        have = drive.image_frames
        if not have:
            raise DataError(drive.path, "no images in this drive")
        missing = sorted(set(frames or []) - set(have))
        if missing:
            raise DataError(drive.path, f"{len(missing)} asked frames have no image, first {missing[0]}")
        self.frames = list(have if frames is None else frames)
        self.names = [f"{f:0{drive.digits}d}" for f in self.frames]
        self.calibration = drive.calibration
        self.has_scans = bool(drive.scan_frames)

    def __iter__(self) -> Iterator[Frame]:
        scans = set(self.drive.scan_frames)
        for f, name in zip(self.frames, self.names, strict=True):
            yield Frame(name, self.drive.image(f), self.drive.scan_path(f) if f in scans else None)


def _scan_files(folder: Path | None) -> list[Path]:
    if folder is None:
        return []
    if not folder.is_dir():
        raise DataError(folder, "scan folder not found")
    return sorted(folder.glob("*.bin"))


class ImageFolder(FrameSource):
    """The PNG / JPEG images of a folder, by name; ``scans``: a folder of .bin files named as the images."""

    def __init__(self, folder: str | Path, scans: str | Path | None = None,
                 calibration: Calibration | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DataError(self.folder, "image folder not found")
        self.images = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.images:
            raise DataError(self.folder, f"no {', '.join(IMAGE_SUFFIXES)} images in this folder")
        self.names = [p.stem for p in self.images]
        self.calibration = calibration
        by_stem = {p.stem: p for p in _scan_files(None if scans is None else Path(scans))}
        self.has_scans = scans is not None
        if self.has_scans:
            missing = [n for n in self.names if n not in by_stem]
            if missing:
                raise DataError(scans, f"{len(missing)} of {len(self.names)} images have no scan named after them, "
                                       f"first {missing[0]}.bin")
        self.scans = [by_stem.get(n) for n in self.names]

    def __iter__(self) -> Iterator[Frame]:
        for path, name, scan in zip(self.images, self.names, self.scans, strict=True):
            yield Frame(name, read_image(path), scan)


class VideoFrames(FrameSource):
    """The frames of a video file (whatever OpenCV's FFmpeg decodes), named by their index (000000, ...);
    ``scans``: a folder of .bin files, the i-th by name for the i-th frame."""

    def __init__(self, path: str | Path, scans: str | Path | None = None,
                 calibration: Calibration | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(self.path, "video file not found")
        capture = cv2.VideoCapture(str(self.path))
        try:
            if not capture.isOpened():
                raise DataError(self.path, "not a video OpenCV can decode")
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        if count <= 0:
            raise DataError(self.path, "the video says it has no frames")
        self.names = [f"{i:06d}" for i in range(count)]
        self.calibration = calibration
        self.has_scans = scans is not None
        self.scans = _scan_files(None if scans is None else Path(scans))
        if self.has_scans and len(self.scans) < count:
            raise DataError(scans, f"{len(self.scans)} scans for the {count} frames of {self.path.name}")

    def __iter__(self) -> Iterator[Frame]:
        capture = cv2.VideoCapture(str(self.path))
        try:
            for i, name in enumerate(self.names):
                ok, bgr = capture.read()
                if not ok:
                    return   # the container's count was high: the video ends here
                yield Frame(name, np.ascontiguousarray(bgr[:, :, ::-1]), self.scans[i] if self.has_scans else None)
        finally:
            capture.release()
