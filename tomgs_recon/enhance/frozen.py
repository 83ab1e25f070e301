"""Flat-field correction (NUC / FFC) frames: frozen repeats and timestamp gaps.

While a microbolometer's shutter is closed the camera repeats its last frame (bit-identical, or
re-read with fresh sensor noise) or drops frames. Real consecutive raw frames are never identical:
thermal raw data carries temporal noise. A frame ``t`` is **frozen** when

* it is bit-identical to frame ``t-1``; or
* its difference to frame ``t-1`` is within sensor noise (:func:`frame_change` <= ``noise_factor`` x
  the change pure noise would give, from :func:`noise_change`), **while the scene moves**: the
  typical change between neighbouring frames (median over a window, :func:`moving_reference`) is at
  least ``motion_factor`` times larger (so the scene clearly moves beyond the noise). A static camera (all changes at noise level) is never
  flagged beyond exact repeats.

``gap_before[t]`` marks a timestamp interval before ``t`` longer than ``gap_factor`` x the median
interval (dropped frames).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

# Laplacian-like mask with zero response to planes; its squared weights sum to 36 (Immerkaer 1996)
_NOISE_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@dataclass
class FrozenConfig:
    noise_factor: float = 1.5
    """change <= 1.5 x the pure-noise change counts as 'within noise'"""
    motion_factor: float = 3.0
    """neighbouring changes must be >= 3 x larger ('the scene moves')"""
    window: int = 15
    """half-width (frames) of the window for the typical change"""
    gap_factor: float = 2.5
    """dt > 2.5 x median dt -> gap_before"""
    subsample: int = 2
    """pixel stride used for the change measures"""


def frame_change(a: np.ndarray, b: np.ndarray, subsample: int = 2) -> float:
    """Mean absolute difference of two frames (every ``subsample``-th pixel), in raw counts."""
    d = a[::subsample, ::subsample].astype(np.float32) - b[::subsample, ::subsample].astype(np.float32)
    return float(np.mean(np.abs(d)))


def noise_change(a: np.ndarray, b: np.ndarray, subsample: int = 2) -> float:
    """Mean absolute difference that pure temporal noise would produce between ``a`` and ``b``.

    The noise sigma of the difference image is estimated robustly with Immerkaer's mask
    (median of |mask * d| / 0.6745 / 6): edges of moving content are sparse and the mask ignores
    offsets and gradients, so the estimate stays at the noise level while the scene moves. For
    Gaussian noise E|d| = sigma * sqrt(2/pi)."""
    d = a[::subsample, ::subsample].astype(np.float32) - b[::subsample, ::subsample].astype(np.float32)
    r = cv2.filter2D(d, cv2.CV_32F, _NOISE_MASK, borderType=cv2.BORDER_REFLECT)[1:-1, 1:-1]
    sigma = float(np.median(np.abs(r))) / 0.6745 / 6.0
    return sigma * float(np.sqrt(2.0 / np.pi))


def moving_reference(change: np.ndarray, exact: np.ndarray, window: int, min_pool: int = 5) -> np.ndarray:
    """Typical change around each frame: median of the changes of the non-repeated frames within
    +-``window`` frames (0 when fewer than ``min_pool`` such frames exist there). The median keeps
    a noisy repeat burst (a minority) and the jump after a burst from dominating."""
    n = len(change)
    ref = np.zeros(n)
    valid = ~exact
    valid[:1] = False  # frame 0 has no change
    for t in range(n):  # loop over frames (cheap scalars), not pixels
        lo, hi = max(1, t - window), min(n, t + window + 1)
        pool = change[lo:hi][valid[lo:hi]]
        ref[t] = float(np.median(pool)) if len(pool) >= min_pool else 0.0
    return ref


def timestamp_gaps(timestamps: Sequence[float], gap_factor: float = 2.5) -> np.ndarray:
    """``gap_before[t]``: the interval before frame t exceeds ``gap_factor`` x the median interval."""
    t = np.asarray(timestamps, np.float64)
    gap = np.zeros(len(t), bool)
    if len(t) < 3:
        return gap
    dt = np.diff(t)
    med = float(np.median(dt))
    if med > 0:
        gap[1:] = dt > gap_factor * med
    return gap


def detect_frozen(raw_frames: Sequence[np.ndarray], timestamps: Sequence[float],
                  cfg: FrozenConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(frozen bool[N], gap_before bool[N]) for raw frames (indexable) and their timestamps [s]."""
    cfg = cfg or FrozenConfig()
    n = len(raw_frames)
    if len(timestamps) != n:
        raise ValueError(f"detect_frozen: {n} frames but {len(timestamps)} timestamps")
    change = np.zeros(n)
    noise = np.zeros(n)
    exact = np.zeros(n, bool)
    prev = raw_frames[0] if n else None
    for t in range(1, n):
        cur = raw_frames[t]
        if cur.shape != prev.shape:
            raise ValueError(f"detect_frozen: frame {t} is {cur.shape}, frame {t - 1} {prev.shape}")
        exact[t] = np.array_equal(cur, prev)
        if not exact[t]:
            change[t] = frame_change(cur, prev, cfg.subsample)
            noise[t] = noise_change(cur, prev, cfg.subsample)
        prev = cur
    within_noise = np.zeros(n, bool)
    within_noise[1:] = exact[1:] | (change[1:] <= cfg.noise_factor * noise[1:])
    ref = moving_reference(change, exact, cfg.window)
    moving = ref >= cfg.motion_factor * np.maximum(change, 1e-12)
    frozen = exact | (within_noise & moving)
    frozen[0] = False
    return frozen, timestamp_gaps(timestamps, cfg.gap_factor)
