"""``WS/manifest.json``: one record per stage, and the up-to-date check that lets reruns skip work.

Record layout (``manifest["stages"][name]``)::

    {"params": {...}, "inputs": {"path": "sha1"...}, "fingerprint": "sha1", "version": "0.1.0",
     "started": iso8601, "finished": iso8601 | null, "seconds": float,
     "status": "running" | "done" | "failed", "figures": {...}, "error": str?}

A stage is up to date when its status is ``done``, its fingerprint (parameters + input
fingerprints + software version) is unchanged and every output it declared still exists.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from tomgs_formats.workspace import Workspace, write_text_atomic

SOFTWARE_VERSION = "0.1.0"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def fingerprint_path(path: str | os.PathLike) -> str:
    """Cheap, content-sensitive fingerprint of a file or folder.

    Files: sha1 of size + mtime_ns + the first and last 64 KiB. Folders: sha1 over the sorted
    fingerprints of every file inside (hidden temporary names skipped). Missing: ``"missing"``.
    """
    p = Path(path)
    if not p.exists():
        return "missing"
    h = hashlib.sha1()
    if p.is_file():
        st = p.stat()
        h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
        with open(p, "rb") as f:
            h.update(f.read(65536))
            if st.st_size > 131072:
                f.seek(-65536, os.SEEK_END)
                h.update(f.read(65536))
        return h.hexdigest()
    for sub in sorted(p.rglob("*")):
        if sub.is_file() and not any(part.startswith(".") for part in sub.relative_to(p).parts):
            h.update(str(sub.relative_to(p)).encode())
            h.update(fingerprint_path(sub).encode())
    return h.hexdigest()


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        try:
            return obj.item()
        except Exception:  # pragma: no cover - arrays
            return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


class Manifest:
    """Read-modify-write access to ``WS/manifest.json`` (always written atomically)."""

    def __init__(self, ws: Workspace):
        self.ws = ws

    def load(self) -> dict:
        p = self.ws.manifest_json
        if not p.exists():
            return {"stages": {}}
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: corrupt manifest ({e})") from e
        data.setdefault("stages", {})
        return data

    def save(self, data: dict) -> None:
        self.ws.root.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.ws.manifest_json, json.dumps(_json_safe(data), indent=2))

    def stage(self, name: str) -> dict | None:
        return self.load()["stages"].get(name)

    def update_stage(self, name: str, **fields: Any) -> None:
        data = self.load()
        rec = data["stages"].setdefault(name, {})
        rec.update(fields)
        self.save(data)


@dataclass
class StageResult:
    """What a stage runner returns: key figures for the manifest and summary, and whether it ran."""

    name: str
    figures: dict = field(default_factory=dict)
    skipped: bool = False
    seconds: float = 0.0


def stage_fingerprint(params: dict, inputs: dict[str, str]) -> str:
    blob = json.dumps({"p": _json_safe(params), "i": inputs, "v": SOFTWARE_VERSION}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()


def run_stage(
    ws: Workspace,
    name: str,
    params: dict,
    inputs: Iterable[str | os.PathLike],
    outputs: Iterable[str | os.PathLike],
    work: Callable[[], dict],
    force: bool = False,
) -> StageResult:
    """Run ``work`` unless the stage is up to date; record everything in the manifest.

    ``work`` must write its outputs atomically and return a dict of key figures. On an exception
    the stage is recorded as ``failed`` (with the message) and the exception propagates.
    """
    inputs = [Path(p) for p in inputs]
    outputs = [Path(p) for p in outputs]
    in_fp = {str(p.relative_to(ws.root) if p.is_relative_to(ws.root) else p): fingerprint_path(p) for p in inputs}
    fp = stage_fingerprint(params, in_fp)
    man = Manifest(ws)
    prev = man.stage(name)
    if (
        not force
        and prev is not None
        and prev.get("status") == "done"
        and prev.get("fingerprint") == fp
        and all(p.exists() for p in outputs)
    ):
        return StageResult(name, dict(prev.get("figures", {})), skipped=True, seconds=0.0)
    t0 = time.perf_counter()
    man.update_stage(
        name, params=params, inputs=in_fp, fingerprint=fp, version=SOFTWARE_VERSION,
        started=_now(), finished=None, status="running", figures={}, error=None,
    )
    try:
        figures = work() or {}
    except BaseException as e:
        man.update_stage(name, status="failed", finished=_now(), error=f"{type(e).__name__}: {e}",
                         seconds=time.perf_counter() - t0)
        raise
    dt = time.perf_counter() - t0
    man.update_stage(name, status="done", finished=_now(), seconds=round(dt, 3), figures=figures)
    return StageResult(name, figures, skipped=False, seconds=dt)
