"""KITTI split files: which frames of which drives make a train / val / test set.

Two line formats are read: the Eigen format of the LiDARTouch lists,
``2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png``, and the Monodepth2 format,
``2011_09_26/2011_09_26_drive_0002_sync 69 l`` (side l = image_02, r = image_03).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from geoservice.errors import DataError


def parse_split_line(line: str, source: str = "<split>", lineno: int = 0) -> tuple[str, int]:
    """(drive relative path ``date/drive``, frame index) of one split line (image_02 only)."""
    parts = line.split()
    try:
        if len(parts) == 1:
            p = Path(parts[0])
            if len(p.parts) < 5 or p.parts[-3] != "image_02":
                raise ValueError
            return f"{p.parts[-5]}/{p.parts[-4]}", int(p.stem)
        if len(parts) in (2, 3):
            if len(parts) == 3 and parts[2] != "l":
                raise ValueError
            return parts[0].strip("/"), int(parts[1])
    except ValueError:
        pass
    raise DataError(source, f"line {lineno}: not a split entry (expected 'date/drive/image_02/data/N.png' "
                            "or 'date/drive N l'): " + line.strip()[:80])


def read_split(path: str | Path) -> dict[str, list[int]]:
    """Frames per drive (``date/drive``), in file order per drive, duplicates removed."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(path, "split file not found") from None
    out: dict[str, list[int]] = defaultdict(list)
    seen = set()
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        drive, frame = parse_split_line(line, str(path), i)
        if (drive, frame) not in seen:
            seen.add((drive, frame))
            out[drive].append(frame)
    if not out:
        raise DataError(path, "split file is empty")
    return dict(out)
