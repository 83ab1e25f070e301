"""Single-frame image I/O: format detected from content (magic bytes), never from the extension.

Real thermal datasets ship 16-bit PNGs named ``.tiff`` (Fieldscale's samples), so every reader
decodes the bytes with OpenCV ``IMREAD_UNCHANGED`` and checks what came back.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError

_MAGIC = {
    b"\x89PNG\r\n\x1a\n": "png",
    b"II*\x00": "tiff",
    b"MM\x00*": "tiff",
    b"\xff\xd8\xff": "jpeg",
}


def sniff_format(path: str | Path) -> str | None:
    """'png' | 'tiff' | 'jpeg' | None, from the first bytes of the file."""
    with open(path, "rb") as f:
        head = f.read(8)
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            return kind
    return None


def read_image(path: str | Path) -> np.ndarray:
    """Read a single-channel frame as uint16 or uint8 (H, W). 3-channel input is converted to gray.

    Raises :class:`InputError` naming the file if it is empty, truncated, corrupt or not an image.
    """
    path = Path(path)
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from e
    if buf.size == 0:
        raise InputError(f"{path}: empty file")
    kind = sniff_format(path)
    if kind is None:
        raise InputError(f"{path}: not a PNG, TIFF or JPEG image")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: corrupt or truncated {kind.upper()} image")
    if kind == "png" and not _png_complete(buf):
        raise InputError(f"{path}: truncated PNG (no IEND chunk)")
    return to_gray(img, str(path))


def _png_complete(buf: np.ndarray) -> bool:
    tail = buf[-12:].tobytes()
    return b"IEND" in tail


def to_gray(img: np.ndarray, where: str = "image") -> np.ndarray:
    """(H,W) uint8/uint16 from an OpenCV-decoded array (gray, BGR or BGRA)."""
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] in (3, 4):
            # thermal stored as RGB is gray replicated; take the luma anyway for safety
            img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
        else:
            raise InputError(f"{where}: unsupported channel count {img.shape[2]}")
    if img.dtype not in (np.uint8, np.uint16):
        if img.dtype in (np.float32, np.float64) or np.issubdtype(img.dtype, np.integer):
            raise InputError(f"{where}: unsupported pixel type {img.dtype} (expected 8- or 16-bit)")
    return np.ascontiguousarray(img)


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write a uint8/uint16 image (gray or 3-channel) as PNG, atomically."""
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: write_png needs uint8/uint16, got {img.dtype}")
    with atomic_file(path) as tmp:
        ok, enc = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise OSError(f"{path}: PNG encoding failed")
        enc.tofile(tmp)
