"""Samples of a KITTI split file (Eigen format, ``date/drive/image_02/data/NNNNNNNNNN.png``) found
under a KITTI raw root."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from geoservice.drive import Drive, open_drive
from geoservice.splits import read_split
from learn.data.dataset import valid_targets


@dataclass
class SplitSamples:
    """The drives and (drive index, frame) samples of a split that exist on disk.

    missing_drives: drives of the split not under the root; dropped: (drive, frame) entries whose
    image, scan or a source frame is missing.
    """

    drives: list[Drive] = field(default_factory=list)
    samples: list[tuple[int, int]] = field(default_factory=list)
    missing_drives: list[str] = field(default_factory=list)
    dropped: list[tuple[str, int]] = field(default_factory=list)


def samples_from_split(split_path: str | Path, kitti_root: str | Path,
                       source_offsets: Sequence[int] = (-1, 1)) -> SplitSamples:
    """Resolve a split against ``kitti_root`` (holding ``date/date_drive_NNNN_sync``), in file order
    per drive. Use ``source_offsets=()`` for evaluation, where no source frame is needed."""
    root = Path(kitti_root)
    out = SplitSamples()
    for name, frames in read_split(split_path).items():
        path = root / name
        if not path.is_dir():
            out.missing_drives.append(name)
            continue
        drive = open_drive(path)
        ok = set(valid_targets(drive, source_offsets))
        index = len(out.drives)
        out.drives.append(drive)
        for f in frames:
            if f in ok:
                out.samples.append((index, f))
            else:
                out.dropped.append((name, f))
    return out
