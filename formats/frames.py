"""``WS/frames.json`` and ``WS/camera.json`` readers and writers.

frames.json::

    {"frames": [{"index": 0, "name": "000000.png", "timestamp": 0.0,
                 "source": "<original file or bag topic@stamp>", "flags": []}, ...]}

Timestamps are seconds, strictly increasing. ``flags`` may hold ``"frozen"`` (a flat-field /
NUC repeat of the previous frame), ``"dropout"`` (a dead frame: all-zero, constant or saturated)
and ``"gap_before"`` (a timestamp gap before the frame). Frozen and dropout frames carry no image
information of their own: they are never tracked, trained on or held out, and are posed by
interpolation.

camera.json::

    {"model": "PINHOLE", "width": 320, "height": 256, "fx": .., "fy": .., "cx": .., "cy": ..,
     "original": {calibration as read, incl. distortion}, "pixel_convention": "..."}
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tomgs_formats.fileio import read_json
from tomgs_formats.images import read_image
from tomgs_formats.workspace import Workspace, write_text_atomic
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.geometry.camera import PinholeCamera

FLAG_FROZEN = "frozen"
FLAG_GAP_BEFORE = "gap_before"
FLAG_DROPOUT = "dropout"


@dataclass
class FrameRecord:
    index: int
    name: str
    timestamp: float
    source: str = ""
    flags: list[str] = field(default_factory=list)

    @property
    def frozen(self) -> bool:
        return FLAG_FROZEN in self.flags

    @property
    def dropout(self) -> bool:
        return FLAG_DROPOUT in self.flags

    @property
    def no_info(self) -> bool:
        """Frozen or dropout: not tracked, not a mapping or held-out view, posed by interpolation."""
        return self.frozen or self.dropout


def check_timestamps(timestamps: list[float], where: str) -> None:
    """Raise ``ValueError`` naming ``where`` and the first offending value if not finite and
    strictly increasing."""
    for i, t in enumerate(timestamps):
        if not math.isfinite(t):
            raise ValueError(f"{where}: timestamp {t!r} at frame {i} is not finite")
    for i in range(1, len(timestamps)):
        if not timestamps[i] > timestamps[i - 1]:
            kind = "duplicate" if timestamps[i] == timestamps[i - 1] else "non-monotonic"
            raise ValueError(
                f"{where}: {kind} timestamp {timestamps[i]!r} at frame {i} "
                f"(previous {timestamps[i - 1]!r})"
            )


def write_frames(ws: Workspace, frames: list[FrameRecord]) -> None:
    check_timestamps([f.timestamp for f in frames], str(ws.frames_json))
    data = {"frames": [asdict(f) for f in frames]}
    write_text_atomic(ws.frames_json, json.dumps(data, indent=1))


def read_frames(ws: Workspace) -> list[FrameRecord]:
    p = ws.frames_json
    if not p.exists():
        raise FileNotFoundError(f"{p}: missing (run `tomgs ingest` first)")
    try:
        data = json.loads(p.read_text())
        frames = [FrameRecord(**{k: f[k] for k in ("index", "name", "timestamp", "source", "flags") if k in f})
                  for f in data["frames"]]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{p}: malformed frames file ({e})") from e
    for i, f in enumerate(frames):
        if f.index != i:
            raise ValueError(f"{p}: frame {i} has index {f.index!r} (indices must be 0..N-1 in order)")
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"{p}: frame name {dup!r} appears more than once (names must be unique)")
    check_timestamps([float(f.timestamp) for f in frames], str(p))
    return frames


def write_camera(ws: Workspace, cam: PinholeCamera, original: dict | None = None) -> None:
    data = {
        "model": "PINHOLE",
        **cam.to_dict(),
        "original": original or {},
        "pixel_convention": PinholeCamera.PIXEL_CONVENTION,
    }
    write_text_atomic(ws.camera_json, json.dumps(data, indent=1))


def read_camera(ws: Workspace) -> PinholeCamera:
    p = ws.camera_json
    if not p.exists():
        raise FileNotFoundError(f"{p}: missing (run `tomgs ingest` first)")
    try:
        d = json.loads(p.read_text())
        return PinholeCamera.from_dict(d)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{p}: malformed camera file ({e})") from e


def read_camera_original(ws: Workspace) -> dict:
    """The calibration as ingest read it (``camera.json["original"]``, incl. ``self_calibration``)."""
    return read_json(ws.camera_json, "malformed camera file").get("original", {})


def raw_path(ws: Workspace, record: FrameRecord) -> Path:
    """The file of ``record``'s ingested raw frame in ``WS/raw``: by index or, failing that, by its
    recorded name; ``MissingArtifactError`` when neither exists."""
    p = ws.raw_frame(record.index)
    if not p.exists() and record.name and (ws.raw_dir / record.name).exists():
        p = ws.raw_dir / record.name
    if not p.exists():
        raise MissingArtifactError(f"{p}: raw frame {record.index} missing (rerun `tomgs ingest`)")
    return p


def read_raw(ws: Workspace, record: FrameRecord) -> np.ndarray:
    """The ingested raw frame of ``record`` (2-D uint16 or uint8, :func:`raw_path`)."""
    p = raw_path(ws, record)
    im = read_image(p)
    if im.ndim != 2:
        raise InputError(f"{p}: raw frames must be single-channel, got shape {im.shape}")
    return im


def read_enhanced(ws: Workspace, index: int, shape: tuple[int, int] | None = None) -> np.ndarray:
    """The 8-bit enhanced frame ``index`` (2-D uint8) from ``WS/enhanced``: the one reader of it.

    Missing, not 8-bit, or (with ``shape`` = (height, width)) not at the working resolution is an
    error naming the file."""
    p = ws.enhanced_frame(index)
    if not p.exists():
        raise MissingArtifactError(f"{p}: enhanced frame {index} missing (run `tomgs enhance` first)")
    im = read_image(p)
    if im.dtype != np.uint8:
        raise InputError(f"{p}: enhanced frames must be 8-bit, got {im.dtype}")
    if shape is not None and im.shape != tuple(shape):
        raise InputError(f"{p}: {im.shape[1]}x{im.shape[0]}, expected the working resolution "
                         f"{shape[1]}x{shape[0]} (camera.json)")
    return im
