"""Image-folder sequences: frames, their timestamps, and the input dispatcher.

Frames
    PNG / TIFF / JPEG (16- or 8-bit), recognised by content: a file counts as a frame when its
    extension is an image extension *or* its first bytes are an image signature (so a corrupt
    ``000003.png`` is reported, never silently skipped). Sorted by name (natural order).
    INPUT may be the image folder itself or a sequence folder holding ``thermal/`` (what
    ``tomgs simulate`` writes) or VIVID's ``Thermal/data/``.

Timestamps (first that applies)
    1. ``times.txt`` / ``timestamps.txt`` in the image folder or a folder above it (up to INPUT's
       parent): one line per frame, either seconds (integers >= 1e14 are nanoseconds) or
       VIVID-style ``YYYY-MM-DD HH:MM:SS.ffffff`` (read as UTC; only differences matter), or
       ``<time> <file name>`` pairs.
    2. numeric file names: names with a decimal point are seconds (``1614072170.123456.png``);
       integer names are nanoseconds when their median step is >= 1e5 (a step of more than a day
       in seconds is implausible), seconds otherwise. Consecutive small integers (< 1e6, step 1,
       e.g. ``000001.png``) are frame counters, not times.
    3. ``--fps F``: t_i = i / F; without it a nominal 30 Hz (:data:`NOMINAL_FPS`) with a warning
       (frame order is all odometry needs; every output then shares that time axis).

Other inputs (:func:`open_input`): bags (:mod:`tomgs_formats.bags`), video files
(:mod:`tomgs_formats.video`), multi-page TIFF stacks (:mod:`tomgs_formats.tiffstack`), or a
folder holding one video file. :class:`FrameSelection` (``--frames A:B``, ``--stride N``) picks
frames by their index in the input; the picked frames keep their own timestamps.
"""
from __future__ import annotations

import datetime as _dt
import re
from decimal import Decimal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from tomgs_formats.images import read_image, sniff_format
from tomgs_recon.errors import InputError

IMAGE_EXTS = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".pgm", ".pnm"}
NOMINAL_FPS = 30.0  # frame rate assumed for inputs without timestamps when --fps is not given
TIME_FILES = ("times.txt", "timestamps.txt")
_DT_RE = re.compile(r"^\s*(\d{4}-\d{2}-\d{2})[ T](\d{2}:\d{2}:\d{2}(?:\.\d+)?)\s*$")
_NUM_RE = re.compile(r"^[+-]?\d+(?:\.\d+)?$")


@dataclass(frozen=True)
class FrameSelection:
    """Frames ``start`` (inclusive) to ``stop`` (exclusive; None = to the end), every ``step``-th,
    by index in the input (Python slice semantics, clamped to the input's length)."""

    start: int = 0
    stop: int | None = None
    step: int = 1

    def indices(self, n: int) -> range:
        return range(n)[self.start:self.stop:self.step]

    @property
    def is_all(self) -> bool:
        return self.start == 0 and self.stop is None and self.step == 1

    def describe(self) -> str:
        return f"--frames {self.start}:{'' if self.stop is None else self.stop} --stride {self.step}"


def parse_selection(frames: str | None, stride: int = 1) -> FrameSelection:
    """:class:`FrameSelection` from ``--frames A:B`` (either side may be empty) and ``--stride N``."""
    if not isinstance(stride, int) or stride < 1:
        raise InputError(f"--stride: expected a positive integer, got {stride!r}")
    spec = (frames or "").strip()
    if not spec or spec == ":":
        return FrameSelection(0, None, stride)
    parts = spec.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a = int(parts[0]) if parts[0].strip() else 0
        b = int(parts[1]) if parts[1].strip() else None
        if a < 0 or (b is not None and b <= a):
            raise ValueError
    except ValueError:
        raise InputError(f"--frames: expected A:B with 0 <= A < B (either may be left out), got {frames!r}") from None
    return FrameSelection(a, b, stride)


def nominal_times(n: int, fps: float | None, where: str, notes: list[str], why: str) -> tuple[np.ndarray, str]:
    """t_i = i / fps for inputs without timestamps; the nominal rate, with a note, when fps is None."""
    if fps is not None and fps > 0:
        return np.arange(n) / float(fps), f"--fps {fps:g}"
    if fps is not None:
        raise InputError(f"--fps: expected a positive frame rate, got {fps!r}")
    notes.append(f"{where}: no timestamps ({why}): frames used in order at a nominal {NOMINAL_FPS:g} Hz "
                 f"(the default; set the rate with --fps)")
    return np.arange(n) / NOMINAL_FPS, f"nominal {NOMINAL_FPS:g} Hz"


class FrameSequence(Protocol):
    """A source of frames: ``len()``, ``where`` (for messages), and ``iter_frames()``.

    ``iter_frames`` yields ``(timestamp_s, source, image)`` in order; ``timestamps`` is the full
    array when known up front (folders) or ``None`` (bags: known only while reading). ``notes``
    are warnings for the user (e.g. nominal timestamps). The selection (``--frames``/``--stride``)
    is applied by the opener, so ``len()`` and ``iter_frames`` cover the selected frames only.
    """

    kind: str
    timestamps: np.ndarray | None
    notes: list[str]

    @property
    def where(self) -> str: ...

    def __len__(self) -> int: ...

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]: ...


def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def is_frame_file(p: Path) -> bool:
    if not p.is_file() or p.name.startswith("."):
        return False
    if p.suffix.lower() in IMAGE_EXTS:
        return True
    try:
        return sniff_format(p) is not None
    except OSError:
        return False


def list_frames(folder: Path) -> list[Path]:
    """Frame files of ``folder``: by numeric value when every name is a number, else natural order."""
    files = [p for p in Path(folder).iterdir() if is_frame_file(p)]
    if files and all(_NUM_RE.match(p.stem) for p in files):
        return sorted(files, key=lambda p: Decimal(p.stem))
    return sorted(files, key=_natural_key)


def find_image_folder(input_path: str | Path) -> Path | None:
    """The folder holding the frames: INPUT, INPUT/thermal, INPUT/Thermal/data (VIVID), INPUT/Thermal."""
    root = Path(input_path)
    if not root.is_dir():
        return None
    cands = [root / "thermal", root / "Thermal" / "data", root / "Thermal", root / "thermal" / "data"]
    for c in cands:
        if c.is_dir() and list_frames(c):
            return c
    if list_frames(root):
        return root
    return None


# --- timestamps ------------------------------------------------------------------------------
def parse_time_lines(path: Path) -> tuple[list[float], list[str] | None]:
    """Times (seconds) from a times file and, for ``<time> <name>`` lines, the names."""
    times: list[float] = []
    names: list[str] = []
    raw_ints: list[bool] = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = _DT_RE.match(s)
        if m:
            d = _dt.datetime.fromisoformat(f"{m.group(1)} {m.group(2)}").replace(tzinfo=_dt.timezone.utc)
            times.append(d.timestamp())
            raw_ints.append(False)
            continue
        parts = s.replace(",", " ").split()
        if not _NUM_RE.match(parts[0]):
            raise InputError(f"{path}:{lineno}: not a timestamp {parts[0]!r}")
        if len(parts) >= 2 and not _NUM_RE.match(parts[1]):
            names.append(Path(parts[1]).name)
        v = float(parts[0])
        raw_ints.append("." not in parts[0])
        times.append(v)
    if not times:
        raise InputError(f"{path}: no timestamps in file")
    arr = np.asarray(times)
    if all(raw_ints) and np.median(np.abs(arr)) >= 1e14:  # integer nanoseconds
        times = [float(v) * 1e-9 for v in times]
    if names and len(names) != len(times):
        raise InputError(f"{path}: some lines have a file name and some do not")
    return times, (names or None)


def times_from_names(paths: list[Path]) -> list[float] | None:
    """Timestamps from numeric file names (see module docstring), or ``None``."""
    stems = [p.stem for p in paths]
    if not stems or not all(_NUM_RE.match(s) for s in stems):
        return None
    vals = np.array([float(s) for s in stems])
    if all("." not in s for s in stems):
        steps = np.diff(vals)
        if vals.max() < 1e6 and (len(vals) == 1 or np.all(steps == 1)):
            return None  # frame counters
        if len(steps) and np.median(steps) >= 1e5:
            return [int(s) * 1e-9 for s in stems]
    return vals.tolist()


def find_times_file(img_dir: Path, input_root: Path) -> Path | None:
    folders = [img_dir]
    p = img_dir
    while p != input_root and p.parent != p:
        p = p.parent
        folders.append(p)
    if img_dir == input_root:
        folders.append(input_root.parent)
    for f in folders:
        for name in TIME_FILES:
            if (f / name).is_file():
                return f / name
    return None


# --- the folder sequence ---------------------------------------------------------------------
@dataclass
class TimedFrames:
    """A :class:`FrameSequence` whose timestamps are known when it is opened (folders, TIFF stacks,
    videos): one per selected frame."""

    path: Path
    """the input (folder of frames, TIFF file, video file)"""
    timestamps: np.ndarray
    """seconds, one per selected frame"""
    time_source: str
    """where the timestamps come from (a file, --fps, nominal rate)"""
    notes: list[str] = field(default_factory=list, kw_only=True)
    """warnings for the user"""
    kind: str = field(default="", kw_only=True)
    """input kind named in messages and the manifest"""

    @property
    def where(self) -> str:
        return str(self.path)

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass
class ImageFolderSequence(TimedFrames):
    paths: list[Path] = field(default_factory=list)
    """one image file per selected frame"""
    kind: str = field(default="folder", kw_only=True)
    """input kind"""

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        for t, p in zip(self.timestamps, self.paths):
            yield float(t), str(p), read_image(p)


def open_image_folder(input_path: str | Path, fps: float | None = None,
                      select: FrameSelection | None = None) -> ImageFolderSequence:
    """Open an image-folder sequence; :class:`InputError` for no frames or invalid timestamps."""
    root = Path(input_path)
    if not root.is_dir():
        raise InputError(f"{root}: input folder not found")
    img_dir = find_image_folder(root)
    if img_dir is None:
        raise InputError(f"{root}: no image frames found (looked in ., thermal/, Thermal/data/)")
    paths = list_frames(img_dir)
    notes: list[str] = []
    tf = find_times_file(img_dir, root)
    if tf is not None:
        times, names = parse_time_lines(tf)
        if names is not None:
            by_name = dict(zip(names, times))
            missing = [p.name for p in paths if p.name not in by_name]
            if missing:
                raise InputError(f"{tf}: no timestamp for frame {missing[0]}")
            times = [by_name[p.name] for p in paths]
        elif len(times) != len(paths):
            raise InputError(f"{tf}: {len(times)} timestamps for {len(paths)} frames in {img_dir}")
        source = str(tf)
    else:
        times = times_from_names(paths)
        source = "file names"
        if times is None:
            times, source = nominal_times(len(paths), fps, str(img_dir), notes,
                                          "no times.txt or timestamps.txt, file names are not times")
    ts = np.asarray(times, dtype=np.float64)
    check_increasing(ts, source if tf is None else str(tf), [p.name for p in paths])
    if select is not None and not select.is_all:
        idx = list(select.indices(len(paths)))
        paths, ts = [paths[i] for i in idx], ts[idx]
    return ImageFolderSequence(img_dir, ts, source, paths=paths, notes=notes)


def check_increasing(ts: np.ndarray, where: str, labels: list[str] | None = None) -> None:
    """:class:`InputError` naming ``where`` and the first duplicate / decreasing timestamp."""
    d = np.diff(np.asarray(ts, dtype=np.float64))
    bad = np.flatnonzero(~(d > 0))
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate" if d[i - 1] == 0 else "non-monotonic"
        lab = f" ({labels[i]})" if labels is not None and i < len(labels) else ""
        raise InputError(f"{where}: {kind} timestamp {float(ts[i])!r} at frame {i}{lab}, "
                         f"previous {float(ts[i - 1])!r}")


def open_input(input_path: str | Path, topic: str | None = None, fps: float | None = None,
               select: FrameSelection | None = None) -> FrameSequence:
    """A bag (ROS1 ``.bag``, ROS2 folder / ``.db3`` / ``.mcap``), a video file, a multi-page TIFF,
    an image folder, or a folder holding a single video file."""
    from tomgs_formats import bags, tiffstack, video

    p = Path(input_path)
    if not p.exists():
        raise InputError(f"{p}: input not found")
    is_folder_seq = p.is_dir() and not (p / "metadata.yaml").is_file() and find_image_folder(p) is not None
    bag = None if is_folder_seq else bags.find_bag(p)
    if bag is not None:
        return bags.open_bag(bag, topic=topic, select=select)
    if topic is not None:
        raise InputError(f"{p}: --topic {topic} given but the input is not a bag")
    if p.is_file():
        if video.is_video_file(p):
            return video.open_video(p, fps=fps, select=select)
        try:
            kind = sniff_format(p)
        except OSError as e:
            raise InputError(f"{p}: cannot read ({e.strerror})") from e
        if kind == "tiff":
            return tiffstack.open_tiff_stack(p, fps=fps, select=select)
        raise InputError(f"{p}: not a bag (.bag, .db3, .mcap), a video ({', '.join(sorted(video.VIDEO_EXTS))}), "
                         f"a multi-page TIFF nor an image folder")
    if not is_folder_seq:
        vids = sorted(q for q in p.iterdir() if q.is_file() and video.is_video_file(q))
        if len(vids) == 1:
            return video.open_video(vids[0], fps=fps, select=select)
        if len(vids) > 1:
            raise InputError(f"{p}: several videos ({', '.join(v.name for v in vids)}); pass one as INPUT")
    return open_image_folder(p, fps=fps, select=select)
