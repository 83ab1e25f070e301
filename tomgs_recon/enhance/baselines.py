"""Baseline 16->8-bit conversions (docs/thermal.md §3): per-frame min-max, naive CLAHE, per-frame
percentile clip, and the sequence-global ("fixed") percentile range.

All take uint8/uint16 (or float) (H, W) frames and return uint8 (H, W). Flat frames map to 0.
"""
from __future__ import annotations

from typing import Iterable

import cv2
import numpy as np

from tomgs_recon.enhance.fieldscale import apply_clahe


def linear_to_u8(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Clip to [lo, hi] and map linearly to 0..255 (rounded). ``hi <= lo`` (a flat range) -> zeros."""
    if not np.isfinite(lo) or not np.isfinite(hi) or hi - lo <= 0:
        return np.zeros(img.shape, np.uint8)
    x = img.astype(np.float32)
    x -= np.float32(lo)
    x *= np.float32(255.0 / (hi - lo))
    np.clip(x, 0, 255, out=x)
    x += 0.5
    return x.astype(np.uint8)


def minmax(img: np.ndarray) -> np.ndarray:
    """Per-frame min-max: (x - min) / (max - min) * 255; all zeros when the frame is flat."""
    return linear_to_u8(img, float(img.min()), float(img.max()))


def naive_clahe(img: np.ndarray, clip: float = 2.0, tiles: int = 8) -> np.ndarray:
    """The paper's "naive CLAHE" baseline: per-frame min-max to 8-bit, then CLAHE 2.0 / 8x8."""
    return apply_clahe(minmax(img), clip, tiles)


def _hist(img: np.ndarray) -> np.ndarray:
    """Exact integer histogram (index = value) of a uint8/uint16 frame."""
    return np.bincount(img.ravel(), minlength=256)


def _hist_percentiles(hist: np.ndarray, lo_pct: float, hi_pct: float) -> tuple[float, float]:
    """Values at the ``lo_pct`` / ``hi_pct`` percent ranks of an integer histogram."""
    c = np.cumsum(hist, dtype=np.int64)
    n = c[-1]
    if n == 0:
        return 0.0, 0.0
    lo = int(np.searchsorted(c, lo_pct / 100.0 * n, side="right"))
    hi = int(np.searchsorted(c, hi_pct / 100.0 * n, side="left"))
    return float(min(lo, len(hist) - 1)), float(min(hi, len(hist) - 1))


def percentile_range(img: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> tuple[float, float]:
    """Per-frame lo/hi percentile values (histogram-based for integer frames, exact ranks)."""
    if img.dtype in (np.uint8, np.uint16):
        return _hist_percentiles(_hist(img), lo_pct, hi_pct)
    lo, hi = np.percentile(img, [lo_pct, hi_pct])
    return float(lo), float(hi)


def percentile(img: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> np.ndarray:
    """Per-frame percentile clip (1 % / 99 %) and linear map to 8-bit."""
    lo, hi = percentile_range(img, lo_pct, hi_pct)
    return linear_to_u8(img, lo, hi)


def sequence_percentile_range(frames: Iterable[np.ndarray], lo_pct: float = 1.0, hi_pct: float = 99.0,
                              subsample: int = 4) -> tuple[float, float]:
    """One lo/hi percentile range from the histogram of all frames, each subsampled by
    ``subsample`` x ``subsample`` (the RRXIO "fixed AGC" preparation, docs/thermal.md §3)."""
    hist = np.zeros(256, np.int64)
    floats = []
    for f in frames:
        s = f[::subsample, ::subsample]
        if s.dtype in (np.uint8, np.uint16):
            h = _hist(s)
            if len(h) > len(hist):
                hist = np.pad(hist, (0, len(h) - len(hist)))
            hist[: len(h)] += h
        else:
            floats.append(s.ravel())
    if floats:
        lo, hi = np.percentile(np.concatenate(floats), [lo_pct, hi_pct])
        return float(lo), float(hi)
    return _hist_percentiles(hist, lo_pct, hi_pct)


def fixed(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fixed range (one range for the whole sequence): flicker-free, low contrast."""
    return linear_to_u8(img, lo, hi)


def to_three_channel(img_u8: np.ndarray) -> np.ndarray:
    """Replicate a gray uint8 frame into 3 identical channels (for tools that need RGB)."""
    return cv2.merge([img_u8, img_u8, img_u8])
