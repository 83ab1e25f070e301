"""Quality figures of 8-bit enhanced frames and the report's contact sheet (pure array code)."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np


def entropy(img_u8: np.ndarray) -> float:
    """Shannon entropy of the 256-bin gray histogram, in bits (0 for a flat frame, <= 8)."""
    h = np.bincount(img_u8.ravel(), minlength=256).astype(np.float64)
    p = h[h > 0] / h.sum()
    return float(-(p * np.log2(p)).sum())


def rms_local_contrast(img_u8: np.ndarray, tile: int = 16, mask: np.ndarray | None = None) -> float:
    """RMS over 16x16 tiles of the gray-level standard deviation inside each tile (gray levels).

    ``mask`` (bool, same shape) keeps only tiles entirely inside it (e.g. to exclude a hot object).
    Leftover right/bottom pixels that do not fill a tile are ignored."""
    h, w = img_u8.shape
    th, tw = h // tile, w // tile
    if th == 0 or tw == 0:
        return float(np.std(img_u8.astype(np.float64)))
    x = img_u8[: th * tile, : tw * tile].astype(np.float64).reshape(th, tile, tw, tile)
    var = x.var(axis=(1, 3))
    if mask is not None:
        m = mask[: th * tile, : tw * tile].reshape(th, tile, tw, tile).all(axis=(1, 3))
        var = var[m]
        if var.size == 0:
            return 0.0
    return float(np.sqrt(var.mean()))


def saturated_pct(img_u8: np.ndarray) -> float:
    """Percentage of pixels at 0 or 255."""
    return float(100.0 * np.count_nonzero((img_u8 == 0) | (img_u8 == 255)) / img_u8.size)


def temporal_flicker(frames_u8: Sequence[np.ndarray]) -> float:
    """Mean absolute change of the frame-mean brightness between consecutive frames (gray levels)."""
    if len(frames_u8) < 2:
        return 0.0
    means = np.array([float(f.mean()) for f in frames_u8])
    return float(np.mean(np.abs(np.diff(means))))


def frame_figures(img_u8: np.ndarray) -> dict:
    return {"entropy": entropy(img_u8), "rms_local_contrast": rms_local_contrast(img_u8),
            "saturated_pct": saturated_pct(img_u8)}


def sequence_figures(frames_u8: Sequence[np.ndarray]) -> dict:
    """Mean per-frame figures plus the temporal flicker of a converted sequence."""
    per = [frame_figures(f) for f in frames_u8]
    out = {k: float(np.mean([p[k] for p in per])) if per else 0.0
           for k in ("entropy", "rms_local_contrast", "saturated_pct")}
    out["flicker"] = temporal_flicker(frames_u8)
    return out


def contact_sheet(rows: dict[str, Sequence[np.ndarray]], thumb_width: int = 200,
                  label_width: int = 150) -> np.ndarray:
    """One row per method (label at the left), one column per frame; returns a uint8 gray image."""
    names = list(rows)
    if not names:
        raise ValueError("contact_sheet: nothing to show")
    h0, w0 = rows[names[0]][0].shape[:2]
    tw = min(thumb_width, w0)
    th = max(1, round(h0 * tw / w0))
    ncol = max(len(v) for v in rows.values())
    pad = 4
    sheet = np.full((len(names) * (th + pad) + pad, label_width + ncol * (tw + pad) + pad), 32, np.uint8)
    for r, name in enumerate(names):
        y = pad + r * (th + pad)
        cv2.putText(sheet, name[:20], (6, y + th // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 255, 1,
                    cv2.LINE_AA)
        for c, img in enumerate(rows[name]):
            x = label_width + pad + c * (tw + pad)
            sheet[y:y + th, x:x + tw] = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
    return sheet
