"""Radiometric mapping values: one sequence-wide linear map between raw counts and the map's value,
an optional linear temperature calibration, per-frame gain/offset fits and false-colour maps.

Why: an 8-bit thermal frame is a per-frame, local tone mapping (Fieldscale, AGC) of the sensor's
counts, while the counts after non-uniformity correction measure the same radiance of a surface
from every view (up to a global drift per frame). The mapper therefore fits the counts, each frame
normalised by the *same* linear map (:class:`Radiometry`), and tone-maps afterwards.

* ``value = (counts - lo) / (hi - lo)``: ``lo``/``hi`` from low/high percentiles of the mapping
  frames' counts widened by a margin, so the map's value (clamped to [0, 1]) has room for the
  drift and for surfaces seen only in a few frames.
* Temperature (optional): ``kelvin = kelvin_per_count * counts + kelvin_offset``, as FLIR's
  TLinear output (e.g. 0.01 K per count; docs/thermal.md §3), or from two known temperatures
  in the scene (:func:`two_point_calibration`). Linear: exact for TLinear streams, an
  approximation of the Planck counts curve over a scene's range otherwise.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import cv2
import numpy as np

COLORMAPS = ("gray", "inferno", "ironbow", "magma", "plasma", "viridis", "turbo")

# An "ironbow"-like palette (black, indigo, magenta-red, orange, yellow, white) as used by thermal
# camera displays; anchor colours are this project's choice, interpolated linearly.
_IRONBOW = ((0.0, (0.0, 0.0, 0.0)), (0.15, (0.13, 0.0, 0.45)), (0.35, (0.55, 0.0, 0.6)),
            (0.55, (0.88, 0.2, 0.25)), (0.75, (0.99, 0.55, 0.0)), (0.9, (1.0, 0.85, 0.15)),
            (1.0, (1.0, 1.0, 0.9)))


@dataclass
class Radiometry:
    """Sequence-wide linear normalisation of counts and an optional linear temperature calibration."""

    lo: float
    """counts at value 0"""
    hi: float
    """counts at value 1"""
    bits: int = 16
    """bit depth of the source counts"""
    kelvin_per_count: float | None = None
    """temperature slope (None = uncalibrated)"""
    kelvin_offset: float = 0.0
    """temperature at 0 counts, K"""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"radiometry: need finite lo < hi, got {self.lo}, {self.hi}")
        if self.kelvin_per_count is not None and not (np.isfinite(self.kelvin_per_count)
                                                      and self.kelvin_per_count > 0 and np.isfinite(self.kelvin_offset)):
            raise ValueError(f"radiometry: kelvin per count must be finite and > 0, got {self.kelvin_per_count}")

    @property
    def calibrated(self) -> bool:
        return self.kelvin_per_count is not None

    @property
    def span(self) -> float:
        return float(self.hi - self.lo)

    def normalise(self, counts) -> np.ndarray:
        """Counts -> the map's value (float32; not clipped)."""
        return ((np.asarray(counts, np.float64) - self.lo) / self.span).astype(np.float32)

    def to_counts(self, value) -> np.ndarray:
        """The map's value -> counts (float64)."""
        return self.lo + np.asarray(value, np.float64) * self.span

    def to_kelvin(self, counts) -> np.ndarray:
        """Counts -> kelvin (float64); only when calibrated."""
        if not self.calibrated:
            raise ValueError("radiometry: no temperature calibration (give --kelvin-per-count or --two-point)")
        return self.kelvin_per_count * np.asarray(counts, np.float64) + self.kelvin_offset

    def with_calibration(self, kelvin_per_count: float | None, kelvin_offset: float = 0.0) -> "Radiometry":
        return Radiometry(self.lo, self.hi, self.bits, kelvin_per_count, kelvin_offset)

    def to_dict(self) -> dict:
        return asdict(self)


def fit_normalisation(frames: Sequence[np.ndarray], mask: np.ndarray | None = None, lo_pct: float = 0.5,
                      hi_pct: float = 99.5, margin: float = 0.1, bits: int = 16,
                      max_pixels: int = 2_000_000) -> Radiometry:
    """The sequence-wide linear map from the counts of ``frames`` (the mapping frames only, one
    shape; an indexable read one frame at a time): [lo_pct, hi_pct] percentiles of their pooled
    pixels (``mask`` True = usable), widened by ``margin`` of the range on each side. Pixels are
    subsampled evenly to ``max_pixels`` (every step-th pixel of the frames end to end)."""
    n = len(frames)
    if n == 0:
        raise ValueError("radiometry: no frames to normalise")
    pooled, offset, step, per = [], 0, 1, None
    for i in range(n):
        a = np.asarray(frames[i], np.float64)
        v = a[mask] if mask is not None else a.ravel()
        if per is None:
            per = v.size
            step = int(np.ceil(per * n / max_pixels)) if per * n > max_pixels else 1
        elif v.size != per:
            raise ValueError(f"radiometry: frame {i} has {v.size} usable pixels, the first {per}")
        pooled.append(v[(-offset) % step::step])
        offset += v.size
    allv = np.concatenate(pooled)
    lo, hi = np.percentile(allv, [lo_pct, hi_pct])
    span = max(float(hi - lo), 1.0)
    return Radiometry(float(lo - margin * span), float(hi + margin * span), int(bits))


def two_point_calibration(counts_a: float, kelvin_a: float, counts_b: float, kelvin_b: float) -> tuple[float, float]:
    """(kelvin_per_count, kelvin_offset) of the line through two (counts, kelvin) points, e.g. two
    surfaces of known temperature measured in the same sequence."""
    if not all(np.isfinite(v) for v in (counts_a, kelvin_a, counts_b, kelvin_b)):
        raise ValueError("two-point calibration: values must be finite")
    if counts_a == counts_b or kelvin_a == kelvin_b:
        raise ValueError("two-point calibration: the two points need different counts and temperatures")
    slope = (kelvin_b - kelvin_a) / (counts_b - counts_a)
    if slope <= 0:
        raise ValueError("two-point calibration: the hotter point must have more counts")
    return float(slope), float(kelvin_a - slope * counts_a)


def fit_gain_offset(x: np.ndarray, y: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares (gain, offset) with ``gain * x + offset ≈ y`` over ``mask`` (the 2-parameter
    per-frame fit of the evaluation); identity when x is constant."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if mask is not None:
        x, y = x[mask], y[mask]
    else:
        x, y = x.ravel(), y.ravel()
    if x.size < 2 or float(x.var()) < 1e-18:
        return 1.0, float(y.mean() - x.mean()) if x.size else 0.0
    g = float(((x - x.mean()) * (y - y.mean())).mean() / x.var())
    return g, float(y.mean() - g * x.mean())


def fill_uncovered(value: np.ndarray, alpha: np.ndarray, min_alpha: float = 0.5, sigma_px: float = 3.0) -> np.ndarray:
    """A rendered radiometric image with the pixels the map does not cover (``alpha`` below
    ``min_alpha``) replaced by a normalised Gaussian average of the covered pixels around them.

    Why: with a background of 0 such a pixel composites towards value 0 (the coldest count of the
    normalisation), not towards the surface's radiance. A held-out view that looks slightly past
    what the mapping views saw (the first frame of a sequence, before the first keyframe) gets a
    strip of such pixels at the image border, and a tone mapping with local statistics
    (Fieldscale's patch minima) then darkens the whole patch around them. Covered pixels are
    returned unchanged; the fill uses the render only. The averaging scale doubles (up to 5 times)
    until every uncovered pixel has covered neighbours."""
    v = np.asarray(value, np.float32)
    ok = np.asarray(alpha) >= min_alpha
    if ok.all() or not ok.any():
        return v
    w = ok.astype(np.float32)
    s = float(sigma_px)
    for _ in range(6):
        num = cv2.GaussianBlur(v * w, (0, 0), s, borderType=cv2.BORDER_REPLICATE)
        den = cv2.GaussianBlur(w, (0, 0), s, borderType=cv2.BORDER_REPLICATE)
        if (den[~ok] > 1e-3).all():
            break
        s *= 2.0
    fill = np.where(den > 1e-3, num / np.maximum(den, 1e-6), float(v[ok].mean()))
    return np.where(ok, v, fill).astype(np.float32)


def colormap(values: np.ndarray, name: str = "gray") -> np.ndarray:
    """False colour of ``values`` in [0, 1] (clipped): float32 [..., 3] RGB in [0, 1]."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    if name == "gray":
        return np.repeat(v[..., None], 3, axis=-1).astype(np.float32)
    if name == "ironbow":
        xs = np.array([p for p, _ in _IRONBOW])
        cols = np.array([c for _, c in _IRONBOW])
        return np.stack([np.interp(v, xs, cols[:, i]) for i in range(3)], axis=-1).astype(np.float32)
    if name not in COLORMAPS:
        raise ValueError(f"colormap {name!r}: choose from {', '.join(COLORMAPS)}")
    from matplotlib import colormaps

    return colormaps[name](v)[..., :3].astype(np.float32)
