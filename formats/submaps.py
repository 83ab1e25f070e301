"""``WS/map/submaps/NN/result.npz``: one finished submap of ``tomgs map --submaps``.

The same npz + JSON container as the mapper checkpoint (:mod:`tomgs_formats.checkpoint`: arrays
and a JSON tree, never a pickle). Content::

    {"version": 1, "key": str (the submap's fingerprint: stage inputs, parameters, its views),
     "index": int, "ply": {means, quats_wxyz, log_scales, opacity_logits, gray} (arrays, one row per
     Gaussian, as ``GaussianModel.to_ply_arrays``), "frames_used": [...], "frames_dropped": [...],
     "support_used": [...] (frame indices), "appearance": [U,2,gh,gw] | None (one grid per used
     frame), "cell_px": int, "sensor_field": [3,fh,fw] | None, "drift": [U] | None, "log": {...}}
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from tomgs_formats.checkpoint import load_checkpoint, save_checkpoint
from tomgs_formats.workspace import Workspace
from tomgs_recon.errors import InputError

SUBMAP_RESULT_VERSION = 1
PLY_NAMES = ("means", "quats_wxyz", "log_scales", "opacity_logits", "gray")


def write_submap_result(path: str | Path, result: dict) -> None:
    """Write a finished submap atomically (``result`` as in the module docstring, without version)."""
    save_checkpoint(path, dict(result, version=SUBMAP_RESULT_VERSION))


def read_submap_result(path: str | Path) -> dict:
    """Read and validate a finished submap; a malformed one raises InputError naming the file."""
    d = load_checkpoint(path)
    try:
        ok = d["version"] == SUBMAP_RESULT_VERSION and isinstance(d["key"], str)
        ply = d["ply"]
        n = len(ply["means"])
        ok = ok and all(isinstance(ply[k], np.ndarray) and len(ply[k]) == n for k in PLY_NAMES)
        used = [int(i) for i in d["frames_used"]]
        app = d["appearance"]
        ok = ok and (app is None or (isinstance(app, np.ndarray) and app.ndim == 4 and len(app) == len(used)))
    except (KeyError, TypeError) as e:
        raise InputError(f"{path}: malformed submap result (no {e})") from None
    if not ok:
        raise InputError(f"{path}: malformed submap result (version, key or array shapes)")
    return d


def remove_submaps(ws: Workspace, keep: int = 0) -> None:
    """Remove the submap folders with an index >= ``keep`` (those another split left; 0 = all)."""
    if not ws.submaps_dir.is_dir():
        return
    for p in ws.submaps_dir.iterdir():
        if p.is_dir() and p.name.isdigit() and int(p.name) >= keep:
            shutil.rmtree(p, ignore_errors=True)
    if not any(ws.submaps_dir.iterdir()):
        ws.submaps_dir.rmdir()
