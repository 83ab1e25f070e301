"""The map stage's JSON documents: ``WS/map/frames.json`` (mapping views), ``train_log.json`` and
``WS/proxy_depth/meta.json``.

``frames.json``::

    {"frames": [frame indices the mapper trained on: kept tracker keyframes + support views],
     "dropped": [tracker keyframes the mapper dropped as redundant],
     "support": [tracked non-keyframes used as photometric-only views],
     "note": "..."}

Render and eval pick held-out frames as every 5th frame *not* in ``frames``.
``train_log.json`` is the mapper's log (per-iteration losses, events, timing) plus the stage's
bookkeeping (:class:`TrainLog`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from tomgs_formats.fileio import read_doc
from tomgs_formats.workspace import Workspace, write_text_atomic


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
    return read_doc(ws.map_frames_json, "mapping frame list", lambda d: MapFrames(
        [int(i) for i in d["frames"]], [int(i) for i in d.get("dropped", [])], [int(i) for i in d.get("support", [])]))


@dataclass
class TrainLog:
    """``WS/map/train_log.json``: the mapper's own log (per-iteration ``iter``/``phase``/``loss``/``l1``/
    ``depth_l1``, events, timing) with the map stage's view bookkeeping beside it, stored flat."""

    mapper: dict
    frames_used: list[int] = field(default_factory=list)
    frames_dropped: list[int] = field(default_factory=list)
    tracker_keyframes: list[int] = field(default_factory=list)
    support_frames: list[int] = field(default_factory=list)
    proxy_depth: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)
    target: str = "enhanced"
    radiometry: dict | None = None
    nuc: dict = field(default_factory=dict)

    STAGE_KEYS = ("frames_used", "frames_dropped", "tracker_keyframes", "support_frames", "proxy_depth",
                  "config", "target", "radiometry", "nuc")

    def to_dict(self) -> dict:
        d = dict(self.mapper)
        d.update({k: getattr(self, k) for k in self.STAGE_KEYS})
        return d


def write_train_log(path: str | Path, log: TrainLog | dict) -> None:
    """Write a train log (``ws.train_log_json``, or a bench output folder's ``train_log.json``)."""
    write_text_atomic(path, json.dumps(log.to_dict() if isinstance(log, TrainLog) else log, default=float))


def read_train_log(ws: Workspace) -> TrainLog | None:
    """The map stage's train log, or None when the map stage has not written one."""
    def parse(d: dict) -> TrainLog:
        stage = {k: d.pop(k) for k in TrainLog.STAGE_KEYS if k in d}
        return TrainLog(d, **stage)
    return read_doc(ws.train_log_json, "train log", parse)


def write_proxy_depth_meta(path: str | Path, prior_kind: str | None, fits: list[dict]) -> None:
    """``proxy_depth/meta.json``: the prior kind and each keyframe's prior fit (scale, shift, residual)."""
    write_text_atomic(path, json.dumps({"prior_kind": prior_kind, "keyframes": fits,
                                        "eq": "12-13 (Splat-SLAM proxy depth)"}, indent=1, default=float))
