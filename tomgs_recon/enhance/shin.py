"""Shin's "temperature-consistent" conversion (ThermalMonoDepth, RA-L 2022; docs/thermal.md §2).

For each frame, over a window of frames around it (default 3):

1. clip every frame to [mean of per-frame minima, mean of per-frame maxima] and scale to [0, 1]
   (:func:`window_range`, :func:`normalise`);
2. build a 30-bin histogram of the whole window over [min, max] of its normalised values, and map
   the frame's pixels in bin x = (min + x·itv, min + (x+1)·itv] linearly onto a sub-interval whose
   width is that bin's share of the window's pixels, stacked cumulatively from min
   (:func:`rearrangement_lut`) - a piecewise-linear equalisation shared by the window;
3. x255, cast to uint8, CLAHE (clip 2, 8x8).

Described quirks kept: a bin empty *in this frame* does not advance the cumulative offset; pixels
exactly at the window minimum fall in no bin and map to 0.

Implementation: frames are integer (uint8/uint16), so the whole mapping is a lookup table over raw
values built from per-frame integer histograms: exact, and independent of the pixel count.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from tomgs_recon.enhance.fieldscale import apply_clahe


@dataclass
class ShinConfig:
    window: int = 3
    """frames per window (ThermalMonoDepth sequence length 3)"""
    bins: int = 30
    """--rearrange-bin 30"""
    clahe_clip: float = 2.0
    """--clahe-clip 2.0"""
    clahe_tiles: int = 8
    """CLAHE tile size 8"""


def window_range(mins: np.ndarray, maxs: np.ndarray) -> tuple[float, float]:
    """Step 1 (``trust_ratio = 1``): tmin = mean of the per-frame minima, tmax = mean of maxima."""
    return float(np.mean(mins)), float(np.mean(maxs))


def normalise(values: np.ndarray, tmin: float, tmax: float) -> np.ndarray:
    """Step 1: clamp to [tmin, tmax] and scale to [0, 1] (a flat window maps to 0)."""
    if tmax - tmin <= 0:
        return np.zeros(values.shape, np.float64)
    return np.clip((values.astype(np.float64) - tmin) / (tmax - tmin), 0.0, 1.0)


def rearrangement_lut(v: np.ndarray, win_counts: np.ndarray, frame_counts: np.ndarray,
                      bins: int = 30) -> np.ndarray:
    """Step 2 as a table: ``v[r]`` is the normalised value of raw value r, ``win_counts[r]`` how many
    window pixels have raw value r, ``frame_counts[r]`` how many of the frame's pixels do.
    Returns the rearranged value in [0, 1] for every raw value r."""
    used = win_counts > 0
    if not used.any():
        return np.zeros(v.shape, np.float64)
    lo, hi = float(v[used].min()), float(v[used].max())
    itv = (hi - lo) / bins
    if itv <= 0:
        return np.zeros(v.shape, np.float64)
    edges = lo + np.arange(bins + 1) * itv
    # window histogram over [lo, hi] (numpy.histogram bins: [a, b), the last one closed)
    hbin = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, bins - 1)
    hist = np.bincount(hbin, weights=win_counts, minlength=bins)[:bins]
    share = hist / hist.sum()
    # bin membership lo + x·itv < v <= lo + (x+1)·itv; the window minimum belongs to no bin
    abin = np.minimum(np.searchsorted(edges, v, side="left") - 1, bins - 1)
    member = abin >= 0
    present = np.bincount(abin[member], weights=frame_counts[member], minlength=bins)[:bins] > 0
    # a bin empty in this frame does not advance the offset (reference quirk)
    step = np.where(present, share, 0.0)
    offset = np.concatenate([[0.0], np.cumsum(step)[:-1]])
    x = np.maximum(abin, 0)
    out = (v - edges[x]) / itv * share[x] + offset[x]
    return np.where(member, out, 0.0)


def _counts(img: np.ndarray) -> np.ndarray:
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"shin: needs uint8/uint16 frames, got {img.dtype}")
    return np.bincount(img.ravel(), minlength=256)


def window_indices(t: int, n: int, window: int) -> range:
    """The ``window`` frames centred on ``t`` (shifted to stay inside 0..n-1)."""
    window = max(1, min(window, n))
    start = min(max(t - window // 2, 0), n - window)
    return range(start, start + window)


def shin_sequence(frames: Sequence[np.ndarray], cfg: ShinConfig | None = None) -> Iterator[np.ndarray]:
    """Yield the uint8 conversion of every frame of ``frames`` (indexable, uint8/uint16)."""
    cfg = cfg or ShinConfig()
    n = len(frames)
    cache: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = {}

    def get(i: int):
        if i not in cache:
            img = frames[i]
            c = _counts(img)
            nz = np.flatnonzero(c)
            cache[i] = (img, c, float(nz[0]), float(nz[-1]))
        return cache[i]

    for t in range(n):
        idx = window_indices(t, n, cfg.window)
        for k in [k for k in cache if k < idx.start]:
            del cache[k]
        items = [get(i) for i in idx]
        size = max(len(it[1]) for it in items)
        win_counts = np.zeros(size, np.float64)
        for it in items:
            win_counts[: len(it[1])] += it[1]
        tmin, tmax = window_range(np.array([it[2] for it in items]), np.array([it[3] for it in items]))
        v = normalise(np.arange(size), tmin, tmax)
        img, fc, _, _ = get(t)
        frame_counts = np.zeros(size, np.float64)
        frame_counts[: len(fc)] = fc
        lut = rearrangement_lut(v, win_counts, frame_counts, cfg.bins)
        lut8 = np.clip(lut * 255.0, 0, 255).astype(np.uint8)  # step 3: x255, cast to uint8
        yield apply_clahe(lut8[img], cfg.clahe_clip, cfg.clahe_tiles)


def shin(img: np.ndarray, cfg: ShinConfig | None = None) -> np.ndarray:
    """Single-frame use: the window is the image itself."""
    return next(shin_sequence([img], cfg))
