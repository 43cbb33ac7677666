"""Samples of a KITTI split file (Eigen format, ``date/drive/image_02/data/NNNNNNNNNN.png``) found
under a KITTI raw root."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from geoservice.kitti.drive import Drive, open_drive
from geoservice.kitti.splits import read_split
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

    @property
    def items(self) -> list[tuple[Drive, int]]:
        """(drive, frame) of every sample, in order."""
        return [(self.drives[i], f) for i, f in self.samples]

    def report(self, what: str, limit: int = 3) -> str | None:
        """One line on what the split lists but cannot be used (None when everything is there)."""
        parts = []
        if self.missing_drives:
            parts.append(f"{len(self.missing_drives)} drives not found (first: {self.missing_drives[0]})")
        if self.dropped:
            listed = ", ".join(f"{d} {f}" for d, f in self.dropped[:limit])
            more = f", and {len(self.dropped) - limit} more" if len(self.dropped) > limit else ""
            parts.append(f"{len(self.dropped)} frames skipped for a missing image, scan or source frame "
                         f"({listed}{more})")
        return f"{what}: " + "; ".join(parts) if parts else None


def samples_from_split(split_path: str | Path, kitti_root: str | Path,
                       source_offsets: Sequence[int] = (-1, 1), depth_root: str | Path | None = None) -> SplitSamples:
    """Resolve a split against ``kitti_root`` (holding ``date/date_drive_NNNN_sync``), in file order
    per drive. Use ``source_offsets=()`` for evaluation, where no source frame is needed.
    ``depth_root``: KITTI's annotated depth tree for the drives' improved ground truth."""
    root = Path(kitti_root)
    out = SplitSamples()
    for name, frames in read_split(split_path).items():
        path = root / name
        if not path.is_dir():
            out.missing_drives.append(name)
            continue
        drive = open_drive(path, depth_root)
        ok = set(valid_targets(drive, source_offsets))
        index = len(out.drives)
        out.drives.append(drive)
        for f in frames:
            if f in ok:
                out.samples.append((index, f))
            else:
                out.dropped.append((name, f))
    return out
