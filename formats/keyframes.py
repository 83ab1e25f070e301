"""``WS/tracking/keyframes.json``: the one reader and writer of the track stage's keyframe document.

::

    {"keyframes": [{"index", "name", "timestamp", "component", "consistent_fraction"}],
     "failures": [{"first", "last", "reason"}],     lost ranges (poses interpolated there)
     "restarts": [frame, ...],                       frames where a new segment started
     "links": [{"frame", "to_frame", "inliers", "scale", "rms"}],   relocalised segments (flow)
     "components": [{"id", "frames", "first", "last", "keyframes", "trajectory", "model"}],
     "frame_component": [one per frame, -1 = not posed],
     "other_keyframes": [keyframes of the components other than the main one],
     "unregistered": [frames outside the main component / without a pose],
     "method": "sfm" | ..., "method_reason": "...",  (the --method runners)
     "working_camera": {PinholeCamera.to_dict()}}

``keyframes`` holds the main component's keyframes only, so map/render/eval use the main one.
Keys that a writer leaves as ``None`` are omitted; a reader gets them back as ``None``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from tomgs_formats.fileio import read_doc
from tomgs_formats.workspace import Workspace, write_text_atomic


@dataclass
class Keyframe:
    index: int
    name: str = ""
    timestamp: float | None = None
    consistent_fraction: float | None = None
    component: int | None = None

    def to_dict(self) -> dict:
        d: dict = {"index": int(self.index), "name": self.name}
        if self.timestamp is not None:
            d["timestamp"] = float(self.timestamp)
        if self.component is not None:
            d["component"] = int(self.component)
        if self.consistent_fraction is not None:
            d["consistent_fraction"] = round(float(self.consistent_fraction), 4)
        return d


@dataclass
class KeyframesDoc:
    """The keyframe document (module docstring); optional parts are ``None`` when not written."""

    keyframes: list[Keyframe]
    failures: list[tuple[int, int, str]] = field(default_factory=list)
    restarts: list[int] = field(default_factory=list)
    unregistered: list[int] = field(default_factory=list)
    working_camera: dict | None = None
    links: list[dict] | None = None
    components: list[dict] | None = None
    frame_component: list[int] | None = None
    other_keyframes: list[Keyframe] | None = None
    method: str | None = None
    method_reason: str | None = None

    @property
    def indices(self) -> list[int]:
        """Frame indices of the main component's keyframes."""
        return [k.index for k in self.keyframes]

    def lost_frames(self) -> list[int]:
        """Frames the tracker lost (every frame of each failure range) followed by the unregistered."""
        lost = [f for a, b, _ in self.failures for f in range(a, b + 1)]
        return lost + list(self.unregistered)

    def to_dict(self) -> dict:
        d: dict = {"keyframes": [k.to_dict() for k in self.keyframes],
                   "failures": [{"first": int(a), "last": int(b), "reason": r} for a, b, r in self.failures],
                   "restarts": [int(f) for f in self.restarts]}
        if self.links is not None:
            d["links"] = list(self.links)
        if self.components is not None:
            d["components"] = list(self.components)
        if self.frame_component is not None:
            d["frame_component"] = [int(c) for c in self.frame_component]
        if self.other_keyframes is not None:
            d["other_keyframes"] = [k.to_dict() for k in self.other_keyframes]
        d["unregistered"] = [int(i) for i in self.unregistered]
        if self.method is not None:
            d["method"], d["method_reason"] = self.method, self.method_reason
        if self.working_camera is not None:
            d["working_camera"] = self.working_camera
        return d


def write_keyframes(path: str | Path, doc: KeyframesDoc) -> None:
    """Write ``doc`` to ``path`` (``ws.keyframes_json``, or its name inside a temporary tracking folder)."""
    write_text_atomic(path, json.dumps(doc.to_dict(), indent=1))


def _keyframe(d: dict) -> Keyframe:
    comp = d.get("component")
    return Keyframe(int(d["index"]), str(d.get("name", "")), d.get("timestamp"), d.get("consistent_fraction"),
                    None if comp is None else int(comp))


def read_keyframes(ws: Workspace) -> KeyframesDoc:
    """``WS/tracking/keyframes.json``; ``MissingArtifactError`` when absent, ``InputError`` naming the
    file when malformed."""
    def parse(d: dict) -> KeyframesDoc:
        others = d.get("other_keyframes")
        fc = d.get("frame_component")
        return KeyframesDoc(
            keyframes=[_keyframe(k) for k in d["keyframes"]],
            failures=[(int(r["first"]), int(r["last"]), str(r.get("reason", ""))) for r in d.get("failures", [])],
            restarts=[int(f) for f in d.get("restarts", [])],
            unregistered=[int(f) for f in d.get("unregistered", [])],
            working_camera=d.get("working_camera"), links=d.get("links"), components=d.get("components"),
            frame_component=None if fc is None else [int(c) for c in fc],
            other_keyframes=None if others is None else [_keyframe(k) for k in others],
            method=d.get("method"), method_reason=d.get("method_reason"))
    return read_doc(ws.keyframes_json, "keyframes file", parse, missing="run `tomgs track` first")
