"""Depth maps on disk: ``.npy`` float32 (H, W) plus an optional colour-mapped PNG preview.

Values are z-depth or disparity as the writer states (see ``kind`` in the stage's meta file);
0 marks invalid pixels.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tomgs_formats.fileio import read_npy
from tomgs_formats.images import write_png
from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError


def write_depth(path: str | Path, depth: np.ndarray, preview: bool = True) -> None:
    """Write ``depth`` (H, W) as float32 ``.npy``; with ``preview`` also ``<stem>.png`` beside it."""
    path = Path(path)
    arr = np.asarray(depth, dtype=np.float32)
    if arr.ndim != 2:
        raise ValueError(f"{path}: depth map must be 2-D, got shape {arr.shape}")
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr)
    if preview:
        write_png(path.with_suffix(".png"), colorize(arr))


def read_depth(path: str | Path) -> np.ndarray:
    path = Path(path)
    arr = read_npy(path, "unreadable depth map")
    if arr.ndim != 2:
        raise InputError(f"{path}: depth map must be 2-D, got shape {arr.shape}")
    return arr.astype(np.float32, copy=False)


def colorize(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """BGR uint8 preview (turbo colormap) of a map; invalid (0 / non-finite) pixels are black."""
    v = np.asarray(values, dtype=np.float64)
    valid = np.isfinite(v) & (v > 0)
    if not valid.any():
        return np.zeros(v.shape + (3,), np.uint8)
    lo = np.percentile(v[valid], 2) if lo is None else lo
    hi = np.percentile(v[valid], 98) if hi is None else hi
    x = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img
