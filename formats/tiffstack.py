"""A multi-page TIFF given as INPUT: one frame per page of its first series (tifffile).

Pages must be single-sample unsigned 8/16-bit frames (:func:`tomgs_formats.images.tiff_frames`).
Timestamps: a ``times.txt`` / ``timestamps.txt`` beside the file with one line per page (same
formats as for image folders), else ``--fps``, else the nominal rate with a warning.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from tomgs_formats.imagefolder import (TIME_FILES, FrameSelection, TimedFrames, check_increasing,
                                       nominal_times, parse_time_lines)
from tomgs_formats.images import tiff_frame, tiff_frames
from tomgs_recon.errors import InputError


@dataclass
class TiffStackSequence(TimedFrames):
    pages: list[int] = field(default_factory=list)
    """the selected pages (indices into the first series)"""
    kind: str = field(default="tiff-stack", kw_only=True)
    """input kind"""

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        import tifffile

        with tifffile.TiffFile(self.path) as tif:
            for t, k in zip(self.timestamps, self.pages):
                yield float(t), f"{self.path}#page{k}", tiff_frame(tif, k, f"{self.path} page {k}")


def open_tiff_stack(path: str | Path, fps: float | None = None,
                    select: FrameSelection | None = None) -> TiffStackSequence:
    import tifffile

    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tif:
            n = tiff_frames(tif, str(path))
    except InputError:
        raise
    except Exception as e:  # tifffile's own error types for unreadable files
        raise InputError(f"{path}: unreadable TIFF ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e
    notes: list[str] = []
    tf = next((path.parent / name for name in TIME_FILES if (path.parent / name).is_file()), None)
    if tf is not None:
        times, _ = parse_time_lines(tf)
        if len(times) != n:
            raise InputError(f"{tf}: {len(times)} timestamps for the {n} pages of {path.name}")
        ts, source = np.asarray(times, np.float64), str(tf)
    else:
        ts, source = nominal_times(n, fps, str(path), notes, "a TIFF stack without times.txt")
    check_increasing(ts, source, None)
    idx = list((select or FrameSelection()).indices(n))
    return TiffStackSequence(path, ts[idx], source, pages=idx, notes=notes)
