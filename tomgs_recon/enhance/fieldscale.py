"""Fieldscale: 14/16-bit thermal -> 8-bit through spatially varying min/max fields.

Gil, Jeon, Kim, "Fieldscale: Locality-Aware Field-based Adaptive Rescaling for Thermal Infrared
Image", RA-L 2024. Steps as described in docs/thermal.md §1.1 (numbered (1)-(8)
below and cited in each function's docstring):

(1) 8x8 grid of patch minima/maxima, (2) local-extrema suppression (LES, threshold T_LES, Chebyshev
radius 2), (3) 3x3 message passing (min grid only decreases, max grid only increases),
(4) bilinear fields at full resolution, (5) optional temporal EMA of the fields (video mode),
(6) per-pixel clip + linear rescale to 0..255, (7) gamma, (8) optional CLAHE.

Two variants:

* ``reference=False`` (default, "fixed"): LES suppresses hot extremes of the **max** grid and cold
  extremes of the **min** grid, synchronous (Jacobi) in float; zero field ranges are guarded.
* ``reference=True``: reproduces the published reference code's behaviour (docs/thermal.md §1.3): LES runs
  twice on the max grid (max mode with ``max_diff``, then min mode with ``min_diff``) and never on the
  min grid, as an in-place raster-order (Gauss-Seidel) scan on the integer grid, so every assignment
  truncates to the input's integer type. Only the 1e-6 range guard differs (the reference produces
  NaN there).

Everything is vectorised over pixels; the grid is 8x8 = 64 cells, so the reference's sequential
Gauss-Seidel scan loops over the 64 cells (never over pixels).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

GRID = 8  # docs/thermal.md §1.1 (1): fixed 8x8 grid of patches


@dataclass
class FieldscaleConfig:
    """Fieldscale parameters (docs/thermal.md §1.2)."""

    t_les: float = 100.0
    """LES threshold T_LES (max_diff = min_diff); paper reproduction 100, reference-code constructor default
    400"""
    iterations: int = 7
    """message-passing rounds; reference default 7 ('optimal')"""
    gamma: float = 1.5
    """reference default 1.5"""
    clahe: bool = True
    """paper reproduction uses CLAHE (clip 2.0, 8x8); README video example off"""
    clahe_clip: float = 2.0
    """CLAHE clip limit (the paper's 2.0)"""
    clahe_tiles: int = 8
    """CLAHE tiles per side (the paper's 8x8)"""
    ema_new: float = 0.1
    """video mode: field = 0.1 * new + 0.9 * previous (docs/thermal.md §1.1 (5))"""
    reference: bool = False
    """reproduce the published code's quirks exactly"""


# ------------------------------------------------------------------------------------------
# (1) grid statistics
# ------------------------------------------------------------------------------------------
def grid_minmax(img: np.ndarray, grid: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """Step (1): per-patch minima and maxima on a ``grid`` x ``grid`` partition.

    Patch = (H // grid) x (W // grid); leftover right/bottom pixels are ignored (as the reference).
    Returns two (grid, grid) arrays of the input's dtype.
    """
    h, w = img.shape
    ph, pw = h // grid, w // grid
    if ph == 0 or pw == 0:
        raise ValueError(f"fieldscale: image {w}x{h} is smaller than the {grid}x{grid} grid")
    blocks = img[: ph * grid, : pw * grid].reshape(grid, ph, grid, pw)
    return blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3))


# ------------------------------------------------------------------------------------------
# (2) local extrema suppression
# ------------------------------------------------------------------------------------------
def _box_sum(g: np.ndarray, k: int) -> np.ndarray:
    """Sum over the k x k neighbourhood (cell included), zero outside the grid."""
    return cv2.boxFilter(g, cv2.CV_64F, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)


_COUNTS: dict[tuple, np.ndarray] = {}


def _box_count(shape: tuple[int, int], k: int) -> np.ndarray:
    """Number of grid cells inside each k x k neighbourhood (borders clipped)."""
    key = (shape, k)
    if key not in _COUNTS:
        _COUNTS[key] = _box_sum(np.ones(shape, np.float64), k)
    return _COUNTS[key]


def _neighbour_extreme(g: np.ndarray, radius: int, mode: str) -> np.ndarray:
    """Max (mode "max") or min ("min") of each cell's neighbours within Chebyshev ``radius``,
    excluding the cell itself, clipped at the borders (sliding window over a padded grid)."""
    k = 2 * radius + 1
    fill = -np.inf if mode == "max" else np.inf
    p = np.pad(g, radius, mode="constant", constant_values=fill)
    win = np.lib.stride_tricks.sliding_window_view(p, (k, k)).reshape(g.shape[0], g.shape[1], k * k)
    others = np.delete(win, (k * k) // 2, axis=2)  # exclude the cell itself
    return others.max(axis=2) if mode == "max" else others.min(axis=2)


def _neighbour_mean(g: np.ndarray, radius: int) -> np.ndarray:
    """Mean of each cell's neighbours within Chebyshev ``radius`` (cell excluded, borders clipped)."""
    k = 2 * radius + 1
    return (_box_sum(g, k) - g) / (_box_count(g.shape, k) - 1.0)


def les_max(g: np.ndarray, max_diff: float) -> np.ndarray:
    """Step (2), "max" mode (synchronous): a cell that is >= all its neighbours (Chebyshev distance
    <= 2) and exceeds their mean by more than ``max_diff`` is set to mean + ``max_diff``."""
    g = g.astype(np.float64)
    mean, nmax = _neighbour_mean(g, 2), _neighbour_extreme(g, 2, "max")
    hit = (g >= nmax) & (g - mean > max_diff)
    return np.where(hit, mean + max_diff, g)


def les_min(g: np.ndarray, min_diff: float) -> np.ndarray:
    """Step (2), "min" mode (synchronous): a cell that is <= all its neighbours and lies more than
    ``min_diff`` below their mean is set to mean - ``min_diff``."""
    g = g.astype(np.float64)
    mean, nmin = _neighbour_mean(g, 2), _neighbour_extreme(g, 2, "min")
    hit = (g <= nmin) & (mean - g > min_diff)
    return np.where(hit, mean - min_diff, g)


def les_reference_inplace(g: np.ndarray, diff: float, mode: str) -> np.ndarray:
    """Step (2) as the reference code runs it: in-place raster scan (Gauss-Seidel, later cells see
    earlier updates) on an integer grid, so each assignment truncates toward zero to the grid's
    dtype (uint16 for 16-bit input). Values are clipped to the dtype's range (the reference would
    wrap). Loops over the 64 grid cells, not pixels."""
    g = g.copy()
    info = np.iinfo(g.dtype) if np.issubdtype(g.dtype, np.integer) else None
    h, w = g.shape
    for i in range(h):
        for j in range(w):
            i0, i1, j0, j1 = max(i - 2, 0), min(i + 3, h), max(j - 2, 0), min(j + 3, w)
            nb = g[i0:i1, j0:j1].astype(np.float64).ravel()
            nb = np.delete(nb, (i - i0) * (j1 - j0) + (j - j0))
            mean, c = nb.mean(), float(g[i, j])
            if mode == "max" and c >= nb.max() and c - mean > diff:
                v = mean + diff
            elif mode == "min" and c <= nb.min() and mean - c > diff:
                v = mean - diff
            else:
                continue
            if info is not None:
                v = min(max(v, info.min), info.max)
            g[i, j] = v  # numpy truncates the float on assignment into an integer grid
    return g


# ------------------------------------------------------------------------------------------
# (3) message passing
# ------------------------------------------------------------------------------------------
def _box3_mean(g: np.ndarray) -> np.ndarray:
    """Mean over the 3x3 neighbourhood (cell included), clipped at the borders."""
    return _box_sum(g, 3) / _box_count(g.shape, 3)


def message_passing(gmin: np.ndarray, gmax: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Step (3): ``iterations`` synchronous rounds; m = 3x3 mean (cell + 8 neighbours);
    min grid <- min(cell, m) (only decreases), max grid <- max(cell, m) (only increases)."""
    gmin = gmin.astype(np.float64)
    gmax = gmax.astype(np.float64)
    for _ in range(iterations):
        gmin = np.minimum(gmin, _box3_mean(gmin))
        gmax = np.maximum(gmax, _box3_mean(gmax))
    return gmin, gmax


# ------------------------------------------------------------------------------------------
# (4) fields, (5) EMA, (6) rescale, (7) gamma, (8) CLAHE
# ------------------------------------------------------------------------------------------
def grids_to_fields(gmin: np.ndarray, gmax: np.ndarray, width: int, height: int,
                    dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Step (4): bilinear (OpenCV half-pixel-centre) upsampling of both grids to full resolution."""
    fmin = cv2.resize(gmin.astype(dtype), (width, height), interpolation=cv2.INTER_LINEAR)
    fmax = cv2.resize(gmax.astype(dtype), (width, height), interpolation=cv2.INTER_LINEAR)
    return fmin, fmax


def ema(prev: np.ndarray | None, new: np.ndarray, alpha_new: float = 0.1) -> np.ndarray:
    """Step (5), video mode: recursive average ``alpha_new * new + (1 - alpha_new) * prev``
    (first frame: ``new``). Applied to the 8x8 grids: bilinear resizing is linear, so this equals
    the reference's EMA of the full-resolution fields."""
    if prev is None:
        return new.astype(np.float64)
    return alpha_new * new + (1.0 - alpha_new) * prev


def rescale_to_fields(img: np.ndarray, fmin: np.ndarray, fmax: np.ndarray) -> np.ndarray:
    """Step (6): clamp min_field down to max_field where it exceeds it, clip each pixel to
    [min_field, max_field], map linearly to 0..255 and truncate to uint8. Ranges below 1e-6 use a
    denominator of 1 (pixel -> 0) instead of dividing by zero."""
    dt = fmin.dtype
    x = img.astype(dt)
    fmin = np.minimum(fmin, fmax)
    rng = fmax - fmin
    rng[rng < 1e-6] = 1.0
    np.clip(x, fmin, fmax, out=x)
    x -= fmin
    x /= rng  # (x - min) / (max - min) * 255, in this order (as the reference)
    x *= dt.type(255.0)  # in [0, 255] by the clip above
    return x.astype(np.uint8)


_GAMMA_LUTS: dict[float, np.ndarray] = {}


def gamma_lut(gamma: float) -> np.ndarray:
    """Step (7): ``out = 255 * (x / 255) ** gamma`` truncated to uint8, as a 256-entry table."""
    lut = _GAMMA_LUTS.get(gamma)
    if lut is None:
        x = np.arange(256, dtype=np.float64)
        lut = (255.0 * (x / 255.0) ** gamma).astype(np.uint8)
        _GAMMA_LUTS[gamma] = lut
    return lut


def apply_gamma(img_u8: np.ndarray, gamma: float) -> np.ndarray:
    """Step (7) applied to an 8-bit image."""
    if gamma == 1.0:
        return img_u8
    return cv2.LUT(img_u8, gamma_lut(gamma))


def apply_clahe(img_u8: np.ndarray, clip: float = 2.0, tiles: int = 8) -> np.ndarray:
    """Step (8): OpenCV CLAHE (clipLimit 2.0, tileGridSize 8x8 by default)."""
    return cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(img_u8)


# ------------------------------------------------------------------------------------------
# Pipelines
# ------------------------------------------------------------------------------------------
def fieldscale_grids(img: np.ndarray, cfg: FieldscaleConfig) -> tuple[np.ndarray, np.ndarray]:
    """Steps (1)-(3): the min and max grids after suppression and message passing (float64)."""
    gmin, gmax = grid_minmax(img)
    if cfg.reference:
        gmax = les_reference_inplace(gmax, cfg.t_les, "max")
        gmax = les_reference_inplace(gmax, cfg.t_les, "min")
    else:
        gmax = les_max(gmax, cfg.t_les)
        gmin = les_min(gmin, cfg.t_les)
    return message_passing(gmin, gmax, cfg.iterations)


def fieldscale_fields(img: np.ndarray, cfg: FieldscaleConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Steps (1)-(4) plus the min <= max clamp of step (6): the full-resolution fields."""
    cfg = cfg or FieldscaleConfig()
    gmin, gmax = fieldscale_grids(img, cfg)
    fmin, fmax = grids_to_fields(gmin, gmax, img.shape[1], img.shape[0],
                                 np.float64 if cfg.reference else np.float32)
    return np.minimum(fmin, fmax), fmax


def finish_u8(x_u8: np.ndarray, cfg: FieldscaleConfig) -> np.ndarray:
    """Steps (7)-(8)."""
    out = apply_gamma(x_u8, cfg.gamma)
    if cfg.clahe:
        out = apply_clahe(out, cfg.clahe_clip, cfg.clahe_tiles)
    return out


def fieldscale(img: np.ndarray, cfg: FieldscaleConfig | None = None) -> np.ndarray:
    """One frame (per-frame mode): raw uint8/uint16 (H, W) -> uint8 (H, W)."""
    cfg = cfg or FieldscaleConfig()
    fmin, fmax = fieldscale_fields(img, cfg)
    return finish_u8(rescale_to_fields(img, fmin, fmax), cfg)


class FieldscaleSequence:
    """Sequence (video) mode: the grids are smoothed by the EMA of step (5) across calls."""

    def __init__(self, cfg: FieldscaleConfig | None = None):
        self.cfg = cfg or FieldscaleConfig()
        self._gmin: np.ndarray | None = None
        self._gmax: np.ndarray | None = None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        gmin, gmax = fieldscale_grids(img, cfg)
        self._gmin = ema(self._gmin, gmin, cfg.ema_new)
        self._gmax = ema(self._gmax, gmax, cfg.ema_new)
        fmin, fmax = grids_to_fields(self._gmin, self._gmax, img.shape[1], img.shape[0],
                                     np.float64 if cfg.reference else np.float32)
        return finish_u8(rescale_to_fields(img, fmin, fmax), cfg)
