"""Atomic file writes and image reading with clear errors."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoservice.errors import DataError


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W) or (H, W, 3) array; colour images are RGB, uint8 or uint16."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Atomically write an (H, W) grey / id image or an (H, W, 3) RGB image as PNG."""
    atomic_write_bytes(path, encode_png(image))


def decode_image(data: bytes, name: str = "<upload>", grey: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) grey) from encoded PNG/JPEG bytes; DataError naming ``name``
    when undecodable."""
    arr = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR) if arr.size else None
    if img is None:
        raise DataError(name, "not a decodable image (expected PNG or JPEG)")
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path: str | Path, grey: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) grey) image from a file; DataError when missing or unreadable."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "image file not found") from None
    except OSError as exc:
        raise DataError(path, f"cannot read image: {exc.strerror}") from None
    if not data:
        raise DataError(path, "image file is empty")
    return decode_image(data, str(path), grey)
