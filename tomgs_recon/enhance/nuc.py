"""Scene-based non-uniformity correction (NUC) of residual fixed-pattern noise.

Microbolometers keep a camera-fixed pattern after the shutter's flat-field correction: column
stripes and per-pixel offsets that do not move with the scene. A static map cannot represent it
and a flow tracker is pulled towards zero motion by it. With a moving camera, the temporal median
of each frame's high-pass ``I - G_sigma * I`` keeps the sensor pattern and averages the scene out;
subtracting it from the raw counts removes the pattern before the 16->8-bit conversion.

Guard: if the estimated pattern explains most of the frames' high-pass energy the camera barely
moved (the "pattern" would be scene detail) and no correction is applied.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np


@dataclass
class NUCConfig:
    enabled: bool = True
    """remove the camera-fixed pattern before enhancement"""
    sigma: float = 4.0
    """px: Gaussian high-pass scale (stripes / pixel offsets are finer)"""
    max_samples: int = 100
    """frames sampled evenly for the median"""
    min_frames: int = 20
    """fewer frames: no correction (median unreliable)"""
    max_explained: float = 0.6
    """skip if pattern variance > this fraction of mean high-pass variance"""


def highpass(img: np.ndarray, sigma: float) -> np.ndarray:
    f = np.asarray(img, dtype=np.float32)
    return f - cv2.GaussianBlur(f, (0, 0), sigma)


def estimate_fixed_pattern(frames: Sequence[np.ndarray], cfg: NUCConfig = NUCConfig(),
                           usable: np.ndarray | None = None) -> tuple[np.ndarray | None, dict]:
    """(pattern float32 (H, W) in input counts, or None when skipped; figures).

    ``usable`` (bool per frame) excludes e.g. frozen (flat-field repeat) frames from the median.
    """
    n = len(frames)
    idx_all = np.arange(n) if usable is None else np.nonzero(np.asarray(usable, bool))[0]
    if not cfg.enabled or cfg.sigma <= 0 or len(idx_all) < cfg.min_frames:
        return None, {"nuc": "off" if not cfg.enabled else f"not applied: {len(idx_all)} frames < {cfg.min_frames}"}
    idx = idx_all[np.linspace(0, len(idx_all) - 1, min(len(idx_all), cfg.max_samples)).round().astype(int)]
    hp = np.stack([highpass(frames[i], cfg.sigma) for i in idx])
    pattern = np.median(hp, axis=0).astype(np.float32)
    explained = float(pattern.var() / max(float(hp.var(axis=(1, 2)).mean()), 1e-12))
    figs = {"nuc_pattern_std": round(float(pattern.std()), 3), "nuc_explained": round(explained, 3)}
    if explained > cfg.max_explained:
        figs["nuc"] = "not applied: camera nearly static (pattern would remove scene detail)"
        return None, figs
    figs["nuc"] = "applied"
    return pattern, figs


def apply_fixed_pattern(img: np.ndarray, pattern: np.ndarray | None) -> np.ndarray:
    """Subtract the pattern, keeping the frame's dtype (uint8/uint16) and range."""
    if pattern is None:
        return img
    hi = 255 if img.dtype == np.uint8 else 65535
    out = np.clip(img.astype(np.float32) - pattern, 0, hi)
    return np.rint(out).astype(img.dtype)


class CorrectedFrames:
    """Indexable view of frames with the fixed pattern removed on access."""

    def __init__(self, frames: Sequence[np.ndarray], pattern: np.ndarray | None):
        self.frames, self.pattern = frames, pattern

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        return apply_fixed_pattern(self.frames[i], self.pattern)
