"""The per-workspace writer lock: one tomgs process writes a workspace at a time.

Every stage that writes ``WS`` holds an exclusive OS file lock on ``WS/.tomgs.lock`` (through
``filelock``, which uses ``fcntl.flock``/``LockFileEx``: the lock dies with its process, so a killed
run never leaves the workspace locked). The owner's stage, start time and pid are written beside it
in ``WS/.tomgs.lock.json`` so a second writer can say who holds it::

    error: WS: workspace busy: enhance since 2026-12-18T12:00:00+00:00 (pid 4242)

The lock is re-entrant inside one process (``tomgs run`` holds it for the whole pipeline while each
stage runner takes it again), and because every writer holds it, the temporary files a writer finds
in the workspace while holding it belong to no live process and may be removed.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import threading
from pathlib import Path
from typing import Iterator

from filelock import FileLock, Timeout

from tomgs_recon.errors import InputError

LOCK_NAME = ".tomgs.lock"
OWNER_NAME = ".tomgs.lock.json"


class WorkspaceBusy(InputError):
    """Another live process holds the workspace's writer lock."""


_guard = threading.Lock()
_held: dict[str, list] = {}  # resolved workspace root -> [FileLock, depth, stage]


def lock_path(root: str | os.PathLike) -> Path:
    return Path(root) / LOCK_NAME


def owner(root: str | os.PathLike) -> dict | None:
    """The recorded owner of the lock (``stage``, ``since``, ``pid``), or None."""
    p = Path(root) / OWNER_NAME
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def workspace_lock(root: str | os.PathLike, stage: str) -> Iterator[None]:
    """Hold the exclusive writer lock of workspace ``root`` (created if missing) for ``stage``.

    Raises :class:`WorkspaceBusy` at once (no waiting) when another process holds it.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    key = str(root.resolve())
    with _guard:
        entry = _held.get(key)
        if entry is not None:
            entry[1] += 1
    if entry is not None:
        try:
            yield
        finally:
            with _guard:
                entry[1] -= 1
        return
    lk = FileLock(str(lock_path(root)), timeout=0, thread_local=False, is_singleton=False)
    try:
        lk.acquire()
    except Timeout:
        info = owner(root) or {}
        who = f"{info.get('stage', '?')} since {info.get('since', '?')} (pid {info.get('pid', '?')})"
        raise WorkspaceBusy(f"{root}: workspace busy: {who}; wait for it to finish") from None
    with _guard:
        _held[key] = [lk, 1, stage]
    try:
        _write_owner(root, stage)
        yield
    finally:
        with _guard:
            _held.pop(key, None)
        with contextlib.suppress(OSError):
            (root / OWNER_NAME).unlink()
        lk.release()


def _write_owner(root: Path, stage: str) -> None:
    info = {"stage": stage, "pid": os.getpid(),
            "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    tmp = root / f".tmp-owner-{os.getpid()}{OWNER_NAME}"
    tmp.write_text(json.dumps(info))
    os.replace(tmp, root / OWNER_NAME)
