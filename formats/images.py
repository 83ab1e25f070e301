"""Single-frame image I/O: format detected from content (magic bytes), never from the extension.

Real thermal datasets ship 16-bit PNGs named ``.tiff`` (Fieldscale's samples), so every reader
decodes the bytes with OpenCV ``IMREAD_UNCHANGED`` and checks what came back. TIFFs that OpenCV
cannot decode (camera software writing no PhotometricInterpretation tag, unusual tag layouts) are
read with tifffile instead: one 8- or 16-bit sample per pixel, the counts as stored (a missing
photometric tag is never taken as "min-is-white"). Multi-page TIFFs as sequences are in
:mod:`tomgs_formats.tiffstack`.
"""
from __future__ import annotations

import contextlib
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
    try:
        with quiet_opencv():
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # e.g. a header declaring more pixels than OpenCV's decoder limit
        why = (str(e).strip().splitlines() or ["decoder error"])[-1].strip()[:160]
        raise InputError(f"{path}: OpenCV refuses to decode this {kind.upper()} ({why})") from None
    if img is None and kind == "tiff":
        return read_tiff_page(path, 0)
    if img is None:
        raise InputError(f"{path}: corrupt or truncated {kind.upper()} image")
    if kind == "png" and not _png_complete(buf):
        raise InputError(f"{path}: truncated PNG (no IEND chunk)")
    return to_gray(img, str(path))


@contextlib.contextmanager
def quiet_opencv():
    """Silence OpenCV's own log lines (a failed decode is reported as an InputError instead)."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        yield
        return
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(old)


def tiff_frames(tif, where: str) -> int:
    """Number of frames in the first series of an open ``tifffile.TiffFile``, after checking that
    they are single-sample unsigned 8/16-bit (:class:`InputError` naming ``where`` otherwise)."""
    if not tif.series or not len(tif.series[0].pages):
        raise InputError(f"{where}: TIFF holds no image")
    series = tif.series[0]
    page = series.pages[0]
    key = getattr(page, "keyframe", None) or page
    spp = int(getattr(key, "samplesperpixel", 1))
    if spp != 1:
        raise InputError(f"{where}: TIFF with {spp} samples per pixel; expected one 8- or 16-bit sample "
                         f"per pixel (a single-channel thermal frame)")
    dt = np.dtype(series.dtype)
    if dt not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise InputError(f"{where}: TIFF pixel type {dt} ({getattr(key, 'bitspersample', '?')} bits per "
                         f"sample); expected unsigned 8- or 16-bit counts")
    return len(series.pages)


def tiff_frame(tif, index: int, where: str) -> np.ndarray:
    """(H, W) frame ``index`` of the first series of an open ``tifffile.TiffFile``."""
    try:
        img = np.asarray(tif.asarray(key=index, series=0))
    except Exception as e:  # tifffile raises its own types for truncated / undecodable data
        raise InputError(f"{where}: corrupt or truncated TIFF image ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    if img.ndim != 2:
        raise InputError(f"{where}: TIFF frame of shape {img.shape}; expected a 2-D frame")
    return np.ascontiguousarray(img.astype(img.dtype.newbyteorder("="), copy=False))


def read_tiff_page(path: str | Path, index: int = 0) -> np.ndarray:
    """Frame ``index`` of a TIFF through tifffile (see module docstring)."""
    import tifffile

    path = Path(path)
    where = str(path) if index == 0 else f"{path} page {index}"
    try:
        with tifffile.TiffFile(path) as tif:
            n = tiff_frames(tif, str(path))
            if not 0 <= index < n:
                raise InputError(f"{path}: TIFF has {n} page(s), no page {index}")
            return tiff_frame(tif, index, where)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{path}: corrupt or truncated TIFF image ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e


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
