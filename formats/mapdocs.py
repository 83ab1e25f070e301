"""The map stage's JSON documents: ``WS/map/frames.json`` (mapping views) and ``train_log.json``.

``frames.json``::

    {"frames": [frame indices the mapper trained on: kept tracker keyframes + support views],
     "dropped": [tracker keyframes the mapper dropped as redundant],
     "support": [tracked non-keyframes used as photometric-only views],
     "note": "..."}

Render and eval pick held-out frames as every 5th frame *not* in ``frames``.
``train_log.json`` is the mapper's log (per-iteration losses, events, timing, the config) as is.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

from tomgs_formats.workspace import Workspace, write_text_atomic
from tomgs_recon.errors import InputError


@dataclass
class MapFrames:
    frames: list[int]
    dropped: list[int] = field(default_factory=list)
    support: list[int] = field(default_factory=list)


def write_map_frames(ws: Workspace, doc: MapFrames) -> None:
    write_text_atomic(ws.map_frames_json, json.dumps(
        {"frames": [int(i) for i in doc.frames], "dropped": [int(i) for i in doc.dropped],
         "support": [int(i) for i in doc.support],
         "note": "mapping views (frame indices): kept tracker keyframes and support views"}, indent=1))


def read_map_frames(ws: Workspace) -> MapFrames | None:
    """The mapping views, or None when the map stage has not written them."""
    p = ws.map_frames_json
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
        return MapFrames([int(i) for i in d["frames"]], [int(i) for i in d.get("dropped", [])],
                         [int(i) for i in d.get("support", [])])
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: malformed mapping frame list ({e})") from e


def write_train_log(ws: Workspace, log: dict) -> None:
    write_text_atomic(ws.train_log_json, json.dumps(log, default=float))
