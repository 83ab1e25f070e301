"""``WS/manifest.json``: one record per stage, and the up-to-date check that lets reruns skip work.

Record layout (``manifest["stages"][name]``)::

    {"params": {...}, "inputs": {"path": "sha1"...}, "fingerprint": "sha1", "version": "0.1.0",
     "outputs": ["relative/path", ...], "pid": int,
     "started": iso8601, "finished": iso8601 | null, "seconds": float,
     "status": "running" | "done" | "failed", "figures": {...}, "error": str?}

A stage is up to date when its status is ``done``, its fingerprint (parameters + input
fingerprints + software version) is unchanged and every output it declared still exists.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from tomgs_formats.workspace import Workspace, write_text_atomic
from tomgs_recon import __version__
from tomgs_recon.errors import InputError

log = logging.getLogger("tomgs")

SOFTWARE_VERSION = __version__  # the one version string (tomgs_recon/__init__.py)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")




class FingerprintCache:
    """Content hashes of files, remembered by (size, mtime_ns, inode) so unchanged files are not reread.

    Kept in ``WS/.tomgs-fingerprints.json``; a file whose size, mtime and inode all match its entry
    is taken to hold the same bytes (the rule ``make`` and ``git``'s index rely on).
    """

    def __init__(self, path: Path | None = None):
        self.path = path
        self.entries: dict[str, list] = {}
        self.dirty = False
        if path is not None and path.is_file():
            try:
                d = json.loads(path.read_text())
                if isinstance(d, dict):
                    self.entries = {k: v for k, v in d.items() if isinstance(v, list) and len(v) == 4}
            except (OSError, ValueError):
                self.entries = {}

    def file_hash(self, p: Path) -> str:
        st = p.stat()
        key = str(p.resolve())
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        hit = self.entries.get(key)
        if hit is not None and hit[:3] == stamp:
            return hit[3]
        h = hashlib.sha1()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()
        self.entries[key] = stamp + [digest]
        self.dirty = True
        return digest

    def save(self) -> None:
        if self.path is not None and self.dirty:
            try:
                write_text_atomic(self.path, json.dumps(self.entries))
            except OSError:  # a read-only workspace still works, only without the cache
                pass
            self.dirty = False


def fingerprint_path(path: str | os.PathLike, cache: FingerprintCache | None = None) -> str:
    """Content fingerprint of a file or folder (independent of modification times).

    Files: sha1 of the size and the whole content (through ``cache`` when given). Folders: sha1 over
    the sorted relative names and file fingerprints inside (hidden temporary names skipped).
    Missing: ``"missing"``.
    """
    p = Path(path)
    if not p.exists():
        return "missing"
    cache = cache if cache is not None else FingerprintCache()
    if p.is_file():
        return hashlib.sha1(f"{p.stat().st_size}:{cache.file_hash(p)}".encode()).hexdigest()
    h = hashlib.sha1()
    for sub in sorted(p.rglob("*")):
        if sub.is_file() and not any(part.startswith(".") for part in sub.relative_to(p).parts):
            h.update(str(sub.relative_to(p)).encode())
            h.update(fingerprint_path(sub, cache).encode())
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


def _rel(ws: Workspace, p: Path) -> str:
    return str(p.relative_to(ws.root) if p.is_relative_to(ws.root) else p)


def upstream_warnings(ws: Workspace, data: dict, name: str, inputs: list[Path]) -> list[str]:
    """Warnings for inputs produced by a stage whose record is not ``done`` (killed or failed).

    A stage's record lists the outputs it declared; an input equal to or inside one of them came
    from that stage. Called under the workspace lock, so a record still ``running`` belongs to a
    writer that was killed; then, as after ``failed``, the input may be left over from an earlier run.
    """
    out = []
    for other, rec in data.get("stages", {}).items():
        status = rec.get("status")
        if other == name or status == "done" or not rec.get("outputs"):
            continue
        produced = [ws.root / o for o in rec["outputs"]]
        hit = [p for p in inputs if any(p == q or p.is_relative_to(q) for q in produced)]
        if hit:
            why = "was interrupted" if status == "running" else f"failed ({rec.get('error') or '?'})"
            out.append(f"{_rel(ws, hit[0])}: the {other} stage that writes it {why} "
                       f"(started {rec.get('started', '?')}); it may be from an earlier run (rerun `tomgs {other}`)")
    return out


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

    Holds the workspace's writer lock (:func:`tomgs_formats.lock.workspace_lock`) throughout, and
    removes temporary leftovers of killed runs from the workspace root first (no live writer can
    own them). Inputs are fingerprinted by content, so rewriting identical files skips the stage.
    Inputs made by a stage recorded as interrupted or failed are used with a warning
    (``tomgs`` logger). ``work`` must write its outputs atomically and return a dict of key figures.
    On an exception the stage is recorded as ``failed`` (with the message) and the exception
    propagates; a rejected input (:class:`InputError`) that left every output untouched leaves the
    manifest as it was, so bad input never changes a good workspace.
    """
    from tomgs_formats.lock import workspace_lock
    from tomgs_formats.workspace import clean_stale_tmp

    inputs = [Path(p) for p in inputs]
    outputs = [Path(p) for p in outputs]
    with workspace_lock(ws.root, name):
        clean_stale_tmp(ws.root)
        cache = FingerprintCache(ws.fingerprint_cache_json)
        in_fp = {_rel(ws, p): fingerprint_path(p, cache) for p in inputs}
        fp = stage_fingerprint(params, in_fp)
        man = Manifest(ws)
        data = man.load()
        prev = data["stages"].get(name)
        for w in upstream_warnings(ws, data, name, inputs):
            log.warning(w)
        if (
            not force
            and prev is not None
            and prev.get("status") == "done"
            and prev.get("fingerprint") == fp
            and all(p.exists() for p in outputs)
        ):
            cache.save()
            return StageResult(name, dict(prev.get("figures", {})), skipped=True, seconds=0.0)
        before = {str(p): fingerprint_path(p, cache) for p in outputs}
        cache.save()
        raw_before = ws.manifest_json.read_bytes() if ws.manifest_json.exists() else None
        t0 = time.perf_counter()
        man.update_stage(
            name, params=params, inputs=in_fp, fingerprint=fp, version=SOFTWARE_VERSION,
            outputs=[_rel(ws, p) for p in outputs], pid=os.getpid(),
            started=_now(), finished=None, status="running", figures={}, error=None,
        )
        try:
            figures = work() or {}
        except BaseException as e:
            if isinstance(e, InputError) and before == {str(p): fingerprint_path(p, cache) for p in outputs}:
                _restore(ws, raw_before)
            else:
                man.update_stage(name, status="failed", finished=_now(), error=f"{type(e).__name__}: {e}",
                                 seconds=time.perf_counter() - t0)
            cache.save()
            raise
        dt = time.perf_counter() - t0
        man.update_stage(name, status="done", finished=_now(), seconds=round(dt, 3), figures=figures)
        cache.save()
        return StageResult(name, figures, skipped=False, seconds=dt)


def _restore(ws: Workspace, raw: bytes | None) -> None:
    """Put back the manifest exactly as it was before a stage that changed nothing."""
    if raw is None:
        ws.manifest_json.unlink(missing_ok=True)
        return
    from tomgs_formats.workspace import atomic_file

    with atomic_file(ws.manifest_json) as tmp:
        tmp.write_bytes(raw)
