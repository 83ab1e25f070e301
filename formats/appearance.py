"""``WS/map/appearance.npz``: the mapper's per-keyframe appearance grids.

Arrays: ``grids`` float32 [K, 2, gh, gw] (channel 0 = gain - 1, channel 1 = bias, on a grid of
``cell_px``-pixel cells, bilinear with half-pixel centres; see ``tomgs_recon.mapping.appearance``),
``frames`` int64 [K] (frame index of each mapping keyframe), ``cell_px`` and ``image_size``
(width, height) as int64 scalars / pairs (``cell_px`` 0: 1 x 1 grids, one gain and offset per
frame), and optionally ``field`` float32 [3, fh, fw], a camera-fixed field (gain - 1, offset,
drift shape) applied to every frame before its own terms, with ``drift`` float32 [K], each
keyframe's drift amplitude. Written atomically.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError


@dataclass
class AppearanceGrids:
    grids: np.ndarray
    """float32 [K, 2, gh, gw]"""
    frames: np.ndarray
    """int64 [K] frame indices"""
    cell_px: int
    """0: the global model (1 x 1 grids, one gain and offset per frame)"""
    width: int
    height: int
    field: np.ndarray | None = None
    """float32 [3, fh, fw] camera-fixed field shared by every frame"""
    drift: np.ndarray | None = None
    """float32 [K] drift amplitude per keyframe (with ``field``)"""


def write_appearance(path: str | Path, app: AppearanceGrids) -> None:
    g = np.asarray(app.grids, np.float32)
    f = np.asarray(app.frames, np.int64)
    if g.ndim != 4 or g.shape[1] != 2 or g.shape[0] != f.shape[0]:
        raise ValueError(f"{path}: grids must be [K, 2, gh, gw] with one frame index each, got {g.shape} / {f.shape}")
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            extra = {} if app.field is None else {"field": np.asarray(app.field, np.float32),
                                                  "drift": np.asarray(app.drift, np.float32).reshape(len(f))}
            np.savez(fh, grids=g, frames=f, cell_px=np.int64(app.cell_px),
                     image_size=np.array([app.width, app.height], np.int64), **extra)


def read_appearance(path: str | Path) -> AppearanceGrids:
    """Read and validate an appearance file; a malformed one raises InputError naming it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            g, f = z["grids"].astype(np.float32), z["frames"].astype(np.int64)
            cell, size = int(z["cell_px"]), z["image_size"].astype(np.int64)
            fld = z["field"].astype(np.float32) if "field" in z.files else None
            drift = z["drift"].astype(np.float32) if "drift" in z.files else None
    except (OSError, KeyError, ValueError) as e:
        raise InputError(f"{path}: not a tomgs appearance file ({e})") from e
    if g.ndim != 4 or g.shape[1] != 2 or g.shape[0] != f.shape[0] or g.shape[0] == 0 or size.shape != (2,):
        raise InputError(f"{path}: grids {g.shape} and frames {f.shape} do not describe K >= 1 keyframes")
    if not np.isfinite(g).all() or (fld is not None and (fld.ndim != 3 or fld.shape[0] != 3
                                                          or not np.isfinite(fld).all() or drift is None
                                                          or drift.shape != f.shape or not np.isfinite(drift).all())):
        raise InputError(f"{path}: grids, field or drift malformed or non-finite")
    return AppearanceGrids(g, f, cell, int(size[0]), int(size[1]), fld, drift)
