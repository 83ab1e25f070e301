"""The tracker's own image: a locally normalised 8-bit frame made from the raw counts.

The enhanced frames are a display tone mapping. How much scene texture survives in them depends
on the method and on what else is in view: with a hot object in the frame, a global stretch
leaves the rest of the scene in a few gray levels (or saturated), and 8-bit AGC footage changes
brightness and contrast from one frame to the next. The flow operator compares frames
photometrically, so both break it. :func:`tracking_image` gives the tracker a representation
that depends on neither:

1. **Robust local mean.** ``d = I - G_s * I`` (Gaussian ``mean_sigma``). Pixels far from their
   local mean (|d| above ``outlier_k`` times the frame's median |d|: the edges and inside of
   hot or cold objects) are weighted down (smoothly) in a second, normalised-convolution local
   mean, so a hot
   object does not drag its surroundings' mean up into a wide halo.
2. **Local contrast.** ``s = sqrt(G_c * d^2)`` (Gaussian ``contrast_sigma``) over the same
   pixels, and ``n = d / (s + eps)``. ``eps`` is ``floor_frac`` times the frame's median ``s``
   (itself proportional to the frame's gain), so flat regions are not raised to full contrast
   while faint wall texture next to a hot object still is.
3. **8-bit mapping.** ``128 + out_gain * clip_at * tanh(n / clip_at)``: unit normalised contrast
   is ``out_gain`` gray levels (about the local contrast of the enhanced frames, so the flow
   operator's gray-level scales keep their meaning); hot-object edges saturate smoothly.

Every statistic is relative to the frame itself, so the image is unchanged (up to quantisation)
when the frame's counts go through a global gain and offset ``a * I + b`` (a > 0), and it is the
same whatever ``tomgs enhance --method`` was used. ``mask`` (static-mask pixels = 0, e.g. a
vehicle hood) is left out of every local statistic, so the mask's edge leaves no halo either;
masked pixels are set to mid-gray. Pure numpy / OpenCV; ~3 ms per 320x256 frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class TrackingImageConfig:
    """Parameters of :func:`tracking_image` (pixels at the working size, 320x256 by default)."""

    mean_sigma: float = 6.0
    """px: Gaussian scale of the local mean (the high-pass cut-off)"""
    contrast_sigma: float = 12.0
    """px: Gaussian scale of the local RMS contrast"""
    outlier_k: float = 4.0
    """|d| > k * median|d|: left out of the local statistics (hot objects)"""
    floor_frac: float = 0.25
    """eps = this * the frame's median local contrast (flat regions stay flat)"""
    out_gain: float = 24.0
    """gray levels per unit of normalised contrast"""
    clip_at: float = 4.0
    """normalised contrast where the tanh soft clip saturates"""


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def _normalised_blur(x: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    """Weighted Gaussian mean of ``x`` with weights ``w`` in [0, 1] (normalised convolution)."""
    num = _smooth(x * w, sigma)
    den = _smooth(w, sigma)
    return num / np.maximum(den, 1e-6)


def tracking_image(frame: np.ndarray, cfg: TrackingImageConfig | None = None,
                   mask: np.ndarray | None = None) -> np.ndarray:
    """Locally normalised uint8 image (H, W) of one raw frame (uint8/uint16/float, 2-D); see the
    module docstring. ``mask`` (H, W): 0 = ignore (static mask)."""
    cfg = cfg or TrackingImageConfig()
    img = np.asarray(frame)
    if img.ndim != 2:
        raise ValueError(f"tracking_image: expected a 2-D frame, got shape {img.shape}")
    f = img.astype(np.float32)
    H, W = f.shape
    valid = np.ones((H, W), np.float32) if mask is None else (np.asarray(mask) > 0).astype(np.float32)
    if valid.sum() < 16:
        return np.full((H, W), 128, np.uint8)
    # pass 1: plain local mean, to find the pixels far from it (hot/cold objects and their edges)
    d = f - _normalised_blur(f, valid, cfg.mean_sigma)
    vb = valid > 0
    scale = float(np.median(np.abs(d[vb])))
    if scale <= 0:
        scale = float(np.abs(d[vb]).mean())
    if scale <= 0:          # a constant frame: nothing to normalise
        return np.where(vb, 128, 128).astype(np.uint8)
    lim = cfg.outlier_k * scale
    # a smooth weight (1/2 at |d| = lim): a pixel near the limit does not flip in or out of the
    # statistics when another part of the frame changes
    inlier = valid / (1.0 + (d / lim) ** 4)
    # a small weight where there are only outliers (inside a large hot object): its own statistics
    weight = np.maximum(inlier, 1e-3 * valid)
    # pass 2: the local mean without them; the outliers keep their (large) deviation
    d = f - _normalised_blur(f, weight, cfg.mean_sigma)
    # local RMS contrast over the inliers, deviations clipped: a hot edge neither sets the
    # contrast of its surroundings nor reaches across the frame through the Gaussian's tails
    dc = np.clip(d, -lim, lim)
    s = np.sqrt(np.maximum(_normalised_blur(dc * dc, weight, cfg.contrast_sigma), 0))
    eps = cfg.floor_frac * float(np.median(s[vb])) + 1e-6 * scale
    n = d / (s + eps)
    out = 128.0 + cfg.out_gain * cfg.clip_at * np.tanh(n / cfg.clip_at)
    out = np.where(vb, out, 128.0)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def tracking_images(frames, cfg: TrackingImageConfig | None = None,
                    mask: np.ndarray | None = None) -> np.ndarray:
    """:func:`tracking_image` of every frame of a sequence: (N, H, W) uint8."""
    return np.stack([tracking_image(fr, cfg, mask) for fr in frames])
