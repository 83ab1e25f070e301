"""Dead frames (``dropout``): frames that hold no scene at all.

Cameras and recorders emit them when a transfer fails, the shutter or a calibration step blanks
the output, or the sensor is blinded: an all-zero buffer, one constant value, or a frame pinned at
the top of the range. Unlike frozen (repeated) frames they would not merely add nothing; they
would wreck every temporal statistic they enter (Fieldscale's field EMA, Shin's windows, the
sequence-wide percentile range, the fixed-pattern median) and the flow tracker.

A frame is dead when its most frequent value covers at least ``mode_fraction`` of the pixels, or
when the 1st-99th percentile spread of its values is at most ``max_spread`` counts. Real thermal
frames carry temporal noise over every pixel, so even a featureless wall spreads over several
counts; this test never looks at the neighbouring frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DropoutConfig:
    mode_fraction: float = 0.9
    """one value on >= 90 % of the pixels: dead (constant / clipped)"""
    max_spread: float = 1.0
    """1st-99th percentile spread <= 1 count: dead (constant plus dither)"""
    subsample: int = 2
    """pixel stride of the measures"""


def dropout_reason(img: np.ndarray, cfg: DropoutConfig | None = None) -> str | None:
    """``"all-zero"`` | ``"saturated"`` | ``"constant"`` for a dead uint8/uint16 frame, else None."""
    cfg = cfg or DropoutConfig()
    if img.dtype not in (np.uint8, np.uint16) or img.ndim != 2:
        raise ValueError(f"dropout: needs a 2-D uint8/uint16 frame, got {img.dtype} {img.shape}")
    v = img[:: cfg.subsample, :: cfg.subsample].ravel()
    if v.size == 0:
        return "constant"
    counts = np.bincount(v)
    mode = int(np.argmax(counts))
    lo, hi = np.percentile(v, [1.0, 99.0])
    if counts[mode] < cfg.mode_fraction * v.size and hi - lo > cfg.max_spread:
        return None
    if int(v.max()) == 0:
        return "all-zero"
    # pinned at a sensor ceiling: 255, 4095 (12-bit), 16383 (14-bit), 65535
    if mode >= 255 and (mode + 1) & mode == 0 and mode == int(v.max()):
        return "saturated"
    return "constant"
