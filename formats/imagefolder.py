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
    3. ``--fps F``: t_i = i / F.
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
TIME_FILES = ("times.txt", "timestamps.txt")
_DT_RE = re.compile(r"^\s*(\d{4}-\d{2}-\d{2})[ T](\d{2}:\d{2}:\d{2}(?:\.\d+)?)\s*$")
_NUM_RE = re.compile(r"^[+-]?\d+(?:\.\d+)?$")


class FrameSequence(Protocol):
    """A source of frames: ``len()``, ``where`` (for messages), and ``iter_frames()``.

    ``iter_frames`` yields ``(timestamp_s, source, image)`` in order; ``timestamps`` is the full
    array when known up front (folders) or ``None`` (bags: known only while reading).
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
class ImageFolderSequence:
    folder: Path
    paths: list[Path]
    timestamps: np.ndarray
    time_source: str
    notes: list[str] = field(default_factory=list)
    kind: str = "folder"

    @property
    def where(self) -> str:
        return str(self.folder)

    def __len__(self) -> int:
        return len(self.paths)

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        for t, p in zip(self.timestamps, self.paths):
            yield float(t), str(p), read_image(p)


def open_image_folder(input_path: str | Path, fps: float | None = None) -> ImageFolderSequence:
    """Open an image-folder sequence; :class:`InputError` for no frames or no/invalid timestamps."""
    root = Path(input_path)
    if not root.is_dir():
        raise InputError(f"{root}: input folder not found")
    img_dir = find_image_folder(root)
    if img_dir is None:
        raise InputError(f"{root}: no image frames found (looked in ., thermal/, Thermal/data/)")
    paths = list_frames(img_dir)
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
            if fps is None or fps <= 0:
                raise InputError(f"{img_dir}: no timestamps (add times.txt or timestamps.txt, or pass --fps)")
            times = [i / float(fps) for i in range(len(paths))]
            source = f"--fps {fps:g}"
    ts = np.asarray(times, dtype=np.float64)
    check_increasing(ts, source if tf is None else str(tf), [p.name for p in paths])
    return ImageFolderSequence(img_dir, paths, ts, source)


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


def open_input(input_path: str | Path, topic: str | None = None, fps: float | None = None) -> FrameSequence:
    """A bag (ROS1 ``.bag``, ROS2 folder / ``.db3`` / ``.mcap``) or an image folder."""
    from tomgs_formats import bags

    p = Path(input_path)
    if not p.exists():
        raise InputError(f"{p}: input not found")
    is_folder_seq = p.is_dir() and not (p / "metadata.yaml").is_file() and find_image_folder(p) is not None
    bag = None if is_folder_seq else bags.find_bag(p)
    if bag is not None:
        return bags.open_bag(bag, topic=topic)
    if p.is_file():
        raise InputError(f"{p}: not a bag (.bag, .db3, .mcap) nor an image folder")
    if topic is not None:
        raise InputError(f"{p}: --topic {topic} given but the input is not a bag")
    return open_image_folder(p, fps=fps)
