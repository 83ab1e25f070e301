"""Video files as INPUT (``.avi``, ``.mp4``, ``.mkv``, ``.mov``, ...): one frame per decoded picture.

Decoding: OpenCV's ``cv2.VideoCapture`` (FFmpeg backend). 8-bit video (the usual AGC output of
thermal cameras, MJPEG / H.264 / ...) is converted to one gray channel. 16-bit gray video (FFV1
or raw ``gray16le`` in ``.mkv`` / ``.avi``) is read with OpenCV's BGR conversion off, which hands
over the decoded 16-bit counts unchanged. Other high-bit-depth pixel formats (10/12/14-bit gray,
big-endian gray16, high-depth YUV: the luma plane is the frame) need PyAV (``pip install av``, the
``video`` extra); without it the error names the file and what to install.

Timestamps: the container's presentation times (``CAP_PROP_POS_MSEC`` per frame, PyAV
``frame.time``) when they increase strictly; else frame index / the container's frame rate;
else ``--fps`` or the nominal rate with a warning. A first pass reads the times and the exact
frame count (container counts are estimates); the second decodes the selected frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from tomgs_formats.imagefolder import FrameSelection, TimedFrames, nominal_times
from tomgs_formats.images import quiet_opencv
from tomgs_recon.errors import InputError

VIDEO_EXTS = {".avi", ".mp4", ".mkv", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".ts", ".wmv", ".flv",
              ".ogv", ".mjpeg", ".mjpg", ".y4m", ".nut"}
GRAY16LE_TAG = b"Y1\x00\x10"   # FFmpeg's raw pixel-format tag of gray16le, as OpenCV reports it
INSTALL_AV = "pip install av (or the tomgs 'video' extra)"


def is_video_file(p: str | Path) -> bool:
    p = Path(p)
    return p.is_file() and p.suffix.lower() in VIDEO_EXTS


def pixel_format_depth(tag: bytes) -> int:
    """Bits per sample encoded in FFmpeg's raw pixel-format tags (``Y1\\0\\x10`` = gray16le,
    ``Y3\\x0b\\x0a`` = yuv420p10le, big-endian ones reversed); 8 for every other tag."""
    if len(tag) == 4:
        if tag[0:1] == b"Y" and tag[1:2] in b"1234" and tag[2] < 32 and 8 < tag[3] <= 16:
            return int(tag[3])
        if tag[3:4] == b"Y" and tag[2:3] in b"1234" and tag[1] < 32 and 8 < tag[0] <= 16:
            return int(tag[0])
    return 8


def _cv_tag(cap) -> bytes:
    v = int(cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT))
    return (v & 0xFFFFFFFF).to_bytes(4, "little")


def _open_cv(path: Path, raw: bool):
    params = [cv2.CAP_PROP_CONVERT_RGB, 0] if raw else []
    with quiet_opencv():
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, params)
    return cap


def _to_gray8(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img)


def _av_gray(frame) -> np.ndarray:
    """(H, W) uint8/uint16 of a PyAV frame: gray formats as they are, else the luma plane."""
    name = frame.format.name
    if name in ("gray", "gray8"):
        return np.ascontiguousarray(frame.to_ndarray())
    depth = max(c.bits for c in frame.format.components)
    if depth <= 8:
        return np.ascontiguousarray(frame.to_ndarray(format="gray"))
    plane = frame.planes[0]
    dt = np.dtype(">u2" if name.endswith("be") else "<u2")
    arr = np.frombuffer(plane, dtype=dt).reshape(plane.height, plane.line_size // 2)[:, : plane.width]
    return np.ascontiguousarray(arr.astype(np.uint16))


@dataclass
class VideoSequence(TimedFrames):
    backend: str = "opencv"
    """'opencv' | 'opencv-raw16' | 'pyav'"""
    bits: int = 8
    """bits per pixel of the decoded frames"""
    frames: list[int] = field(default_factory=list)
    """selected frame indices"""
    total: int = 0
    """decoded frames in the file"""
    kind: str = field(default="video", kw_only=True)
    """input kind"""

    def __post_init__(self):
        self._wanted = set(self.frames)

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        if not self.frames:
            return
        want = dict(zip(self.frames, self.timestamps))
        last = self.frames[-1]
        for i, img in self._decode(last):
            if i in want:
                yield float(want[i]), f"{self.path}#frame{i}", img

    def _decode(self, last: int) -> Iterator[tuple[int, np.ndarray]]:
        if self.backend == "pyav":
            import av

            with av.open(str(self.path)) as c:
                for i, fr in enumerate(c.decode(video=0)):
                    yield i, _av_gray(fr)
                    if i >= last:
                        return
            raise InputError(f"{self.path}: video ended before frame {last} (the file changed while reading?)")
        cap = _open_cv(self.path, raw=self.backend == "opencv-raw16")
        try:
            for i in range(last + 1):
                with quiet_opencv():
                    ok = cap.grab()
                if not ok:
                    raise InputError(f"{self.path}: video ended at frame {i}, {self.total} were counted "
                                     f"(the file changed while reading?)")
                if i not in self._wanted:
                    continue
                ok, img = cap.retrieve()
                if not ok or img is None:
                    raise InputError(f"{self.path}: frame {i} could not be decoded")
                if self.backend == "opencv-raw16":
                    if img.dtype != np.uint16 or img.ndim != 2:
                        raise InputError(f"{self.path}: frame {i} decoded as {img.dtype} {img.shape}, "
                                         f"expected 16-bit gray; {INSTALL_AV} to read it with PyAV")
                    yield i, np.ascontiguousarray(img)
                else:
                    yield i, _to_gray8(img)
        finally:
            cap.release()


def _scan_cv(cap) -> list[float]:
    times = []
    while True:
        with quiet_opencv():
            ok = cap.grab()
        if not ok:
            break
        times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    return times


def _scan_av(path: Path) -> tuple[list[float | None], float, int]:
    import av

    times: list[float | None] = []
    bits = 8
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise InputError(f"{path}: no video stream")
            st = c.streams.video[0]
            rate = float(st.average_rate or 0.0)
            for fr in c.decode(st):
                if not times:
                    bits = max(cc.bits for cc in fr.format.components)
                times.append(fr.time)
    except InputError:
        raise
    except Exception as e:  # PyAV raises av.error.* for unreadable files
        raise InputError(f"{path}: unreadable video ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e
    return times, rate, bits


def _time_axis(times: list, rate: float, fps: float | None, path: Path, notes: list[str]):
    n = len(times)
    if n and all(t is not None for t in times):
        ts = np.asarray(times, np.float64)
        if n == 1 or np.all(np.diff(ts) > 0):
            return ts - ts[0], "container timestamps"
    if rate > 0:
        notes.append(f"{path}: container timestamps missing or not increasing; using frame index / "
                     f"{rate:g} fps (the container's frame rate)")
        return np.arange(n) / rate, f"container frame rate {rate:g} fps"
    return nominal_times(n, fps, str(path), notes, "the container gives neither times nor a frame rate")


def open_video(path: str | Path, fps: float | None = None, select: FrameSelection | None = None) -> VideoSequence:
    """Open a video file (see module docstring); :class:`InputError` naming the file otherwise."""
    path = Path(path)
    notes: list[str] = []
    cap = _open_cv(path, raw=False)
    backend, bits, tag = "opencv", 8, b""
    if cap.isOpened():
        tag = _cv_tag(cap)
        bits = pixel_format_depth(tag)
        if bits > 8:
            cap.release()
            if tag == GRAY16LE_TAG:
                backend = "opencv-raw16"
                cap = _open_cv(path, raw=True)
            else:
                backend = "pyav"
    else:
        backend = "pyav"
    if backend == "pyav":
        try:
            import av  # noqa: F401
        except ImportError:
            why = (f"{bits}-bit video (pixel format {_tag_text(tag)}) that OpenCV does not decode losslessly"
                   if bits > 8 else "OpenCV cannot open this video")
            raise InputError(f"{path}: {why}; {INSTALL_AV} to read it") from None
    if backend == "pyav":
        times, rate, bits = _scan_av(path)
    else:
        rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        times = _scan_cv(cap)
        cap.release()
    if not times:
        raise InputError(f"{path}: no decodable video frames")
    ts, source = _time_axis(times, rate, fps, path, notes)
    idx = list((select or FrameSelection()).indices(len(ts)))
    return VideoSequence(path, ts[idx], source, backend=backend, bits=16 if bits > 8 else 8, frames=idx,
                         total=len(ts), notes=notes)


def _tag_text(tag: bytes) -> str:
    return "".join(chr(b) if 32 <= b < 127 else f"\\x{b:02x}" for b in tag)
