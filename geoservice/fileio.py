"""Atomic file writes, reading files and images with clear errors, image sizes from their headers."""

from __future__ import annotations

import contextlib
import io
import os
import secrets
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoservice import jsonio
from geoservice.errors import DataError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NPY_MAGIC = b"\x93NUMPY"
# JPEG start-of-frame markers (they hold the image size); C4, C8 and CC are other segments.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[Path]:
    """A fresh temporary name beside ``path``, renamed onto it when the block ends; removed when the
    block raises (a killed writer leaves the old ``path`` whole)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one, never a part.

    The file gets the mode a plain ``open(path, "w")`` would give (0666 less the umask). ``durable``:
    fsync before the rename, so the new content also survives a crash of the machine; without it a
    killed process still never leaves a partial file, but a machine crash may (callers that pass
    False check what they wrote, e.g. the sparsify journal's CRC-32).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _replacing(path) as tmp:
        # os.open with 0o666 lets the kernel apply the umask (mkstemp would force 0600).
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Strict JSON (non-finite numbers as null), indented, atomically."""
    atomic_write_text(path, jsonio.dumps(obj, indent=1) + "\n")


def read_file_bytes(path: str | Path, what: str) -> bytes:
    """The bytes of a file; DataError naming it when it is missing or unreadable (``what``: "scan",
    "image", ... for the message)."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, f"{what} file not found") from None
    except OSError as exc:
        raise DataError(path, f"cannot read {what}: {exc.strerror}") from None


def _npy_shape(data: bytes, name: str) -> tuple[int, ...]:
    """The array shape in a .npy header; DataError unless it is an (H, W, 3) or (H, W) uint8 array."""
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(buf)
    except ValueError as exc:
        raise DataError(name, f"not a readable .npy header ({exc})") from None
    if dtype != np.uint8 or not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)):
        raise DataError(name, f"a .npy image must be (H, W, 3) RGB or (H, W) grey uint8, this one is {shape} {dtype}")
    return tuple(shape)


def image_header_size(data: bytes, name: str) -> tuple[int, int]:
    """(width, height) from the first bytes of a PNG, a JPEG or a .npy uint8 array, without decoding;
    DataError naming ``name`` for other bytes."""
    if data.startswith(NPY_MAGIC):
        h, w = _npy_shape(data, name)[:2]
        return int(w), int(h)
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise DataError(name, "truncated PNG (no IHDR header)")
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD9)):  # markers without a length
                i += 2
                continue
            (length,) = struct.unpack(">H", data[i + 2:i + 4])
            if marker in _SOF and i + 9 <= len(data):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return int(w), int(h)
            i += 2 + length
        raise DataError(name, "not a decodable JPEG (no frame header)")
    raise DataError(name, f"not a PNG, JPEG or .npy image (it starts with {data[:8]!r})")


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
    """(H, W, 3) uint8 RGB (or (H, W) grey) from encoded PNG/JPEG bytes, or from a .npy of the decoded
    pixels (``np.save`` of an (H, W, 3) RGB or (H, W) grey uint8 array: no decoding at all, 0.3 against
    10 ms for a 1242x375 PNG; grey from its RGB is OpenCV's conversion, which may differ by one level
    from a PNG decoder's); DataError naming ``name`` when undecodable."""
    if data.startswith(NPY_MAGIC):
        return _decode_npy(data, name, grey)
    arr = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR) if arr.size else None
    if img is None:
        raise DataError(name, "not a decodable image (expected PNG or JPEG)")
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _decode_npy(data: bytes, name: str, grey: bool) -> np.ndarray:
    shape = _npy_shape(data, name)
    try:
        img = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise DataError(name, f"truncated or damaged .npy image ({exc.__class__.__name__})") from None
    if len(shape) == 2:
        if not grey:
            raise DataError(name, "a colour image is needed: (H, W, 3) RGB uint8, this .npy is (H, W) grey")
        return np.ascontiguousarray(img)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY) if grey else np.ascontiguousarray(img)


def read_image(path: str | Path, grey: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) grey) image from a file; DataError when missing or unreadable."""
    path = Path(path)
    data = read_file_bytes(path, "image")
    if not data:
        raise DataError(path, "image file is empty")
    return decode_image(data, str(path), grey)
