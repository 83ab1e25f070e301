"""Where tomgs may write outside a workspace, and what it may replace there.

Rules (every command that writes a user-named path: ``export``, ``render --out``, ``simulate``):

* A folder OUT is replaced only when it is new, empty, or carries the marker file ``marker`` that
  tomgs itself wrote into it (an earlier export of the same kind). Any other non-empty OUT is
  refused unless ``overwrite`` is given.
* An OUT that **is** a workspace or **contains** one is always refused, ``overwrite`` or not.
  An OUT that lies **inside** a workspace is refused unless ``overwrite`` is given, and even then
  it may not be one of the workspace's own stage folders or files.
* A file OUT that exists is refused unless tomgs wrote it (a TUM header says so) or ``overwrite``
  is given; a file inside a workspace is never overwritten.

A workspace is recognised by its ``manifest.json`` or ``frames.json`` (the files ingest writes).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from tomgs_formats.workspace import FINGERPRINT_CACHE
from tomgs_recon.errors import InputError

WORKSPACE_MARKERS = ("manifest.json", "frames.json")
EXPORT_MARKER = ".tomgs-export.json"
# top-level names a workspace's stages own (never an export target, even with --overwrite)
WORKSPACE_ENTRIES = ("frames.json", "camera.json", "raw", "mask.png", "manifest.json", "groundtruth.txt",
                     "enhanced", "priors", "tracking", "proxy_depth", "map", "renders", "eval", "mesh",
                     "renders_custom")
SIGNATURE = b"written by tomgs"  # in the header line of the TUM files tomgs writes (PLY headers stay
# exactly graphdeco's, which strict loaders expect, so an existing PLY needs --overwrite)
_HOUSEKEEPING = (".tomgs.lock", ".tomgs.lock.json", FINGERPRINT_CACHE)


def is_workspace(path: str | os.PathLike) -> bool:
    p = Path(path)
    return p.is_dir() and any((p / m).is_file() for m in WORKSPACE_MARKERS)


def enclosing_workspace(path: str | os.PathLike) -> Path | None:
    """The workspace that ``path`` lies strictly inside, if any."""
    p = Path(path).resolve()
    for parent in p.parents:
        if is_workspace(parent):
            return parent
    return None


def contained_workspace(path: str | os.PathLike) -> Path | None:
    """A workspace at or below folder ``path``, if any (a full walk: only run before replacing it)."""
    p = Path(path)
    if is_workspace(p):
        return p
    for dirpath, dirnames, filenames in os.walk(p):
        if any(m in filenames for m in WORKSPACE_MARKERS) and Path(dirpath) != p:
            return Path(dirpath)
    return None


def is_empty_dir(path: Path) -> bool:
    """True for a folder holding nothing but tomgs's own lock/cache files."""
    return path.is_dir() and all(c.name in _HOUSEKEEPING for c in path.iterdir())


def _inside_check(out: Path, overwrite: bool) -> None:
    ws = enclosing_workspace(out)
    if ws is None:
        return
    if not overwrite:
        raise InputError(f"{out}: lies inside the workspace {ws} (choose a path outside it, or pass --overwrite)")
    top = out.resolve().relative_to(ws.resolve()).parts[0]
    if top in WORKSPACE_ENTRIES:
        raise InputError(f"{out}: is part of the workspace {ws} ({top}); tomgs never writes an export there")


def check_output_dir(out: str | os.PathLike, marker: str, overwrite: bool = False) -> Path:
    """Validate folder ``out`` as a target that :func:`atomic_dir` may replace (see module rules).

    ``marker`` is the marker file name of the writing command; a folder that carries it was written
    by that command and may be replaced without ``overwrite``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.exists():
        if is_workspace(out):
            raise InputError(f"{out}: is a tomgs workspace; tomgs never replaces a workspace (choose a new OUT)")
        own = (out / marker).is_file()
        if not own and not is_empty_dir(out) and not overwrite:
            raise InputError(f"{out}: folder is not empty and was not written by tomgs (no {marker}); "
                             "choose a new OUT, or pass --overwrite to replace it")
        inner = contained_workspace(out)
        if inner is not None:
            raise InputError(f"{out}: contains the tomgs workspace {inner}; tomgs never replaces a workspace")
    _inside_check(out, overwrite)
    return out


def check_output_file(out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Validate file ``out`` as a target (see module rules)."""
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{out}: is a folder (a file path is expected)")
    _inside_check(out, overwrite)
    if out.exists():
        if enclosing_workspace(out) is not None:
            raise InputError(f"{out}: exists inside a workspace; tomgs never overwrites it (choose a new path)")
        if not overwrite and not written_by_tomgs(out):
            raise InputError(f"{out}: file exists and was not written by tomgs (choose a new path, "
                             "or pass --overwrite to replace it)")
    return out


def written_by_tomgs(path: Path) -> bool:
    """True for a file whose header carries tomgs's signature (the TUM header line)."""
    try:
        with open(path, "rb") as f:
            return SIGNATURE in f.read(4096)
    except OSError:
        return False


def write_marker(folder: str | os.PathLike, marker: str, info: dict) -> None:
    """Record in ``folder`` that tomgs wrote it (what and from where)."""
    (Path(folder) / marker).write_text(json.dumps(info, indent=1, default=str) + "\n")


def read_marker(folder: str | os.PathLike, marker: str) -> dict | None:
    """What :func:`write_marker` recorded in ``folder`` (``{}`` when unreadable), or None when absent."""
    p = Path(folder) / marker
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return d if isinstance(d, dict) else {}


def check_workspace_root(root: str | os.PathLike) -> None:
    """A folder used as a new workspace must be new, empty or already a tomgs workspace."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise InputError(f"{root}: exists and is not a folder (a workspace folder is expected)")
    if root.is_dir() and not is_workspace(root) and not is_empty_dir(root):
        raise InputError(f"{root}: folder is not empty and is not a tomgs workspace (no manifest.json); "
                         "choose a new or empty workspace folder")
    inside = enclosing_workspace(root)
    if inside is not None:
        raise InputError(f"{root}: lies inside the workspace {inside}; choose a folder outside it")
