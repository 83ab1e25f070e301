"""Proxy depth for mapping (paper eq. 12–13; Splat-SLAM ``src/mapper.py::get_w2c_and_depth``).

Per keyframe the tracker gives a z-depth map ``D_t`` and a multi-view-consistency mask ``V``
(low-error pixels). The monocular prior ``P`` is cleaned, aligned to ``D_t`` by a least-squares
scale/shift on pixels that are both multi-view-consistent and prior-valid (eq. 12), and used to
fill the high-error pixels (eq. 13)::

    (θ, γ) = argmin Σ_{p ∈ V ∩ V_P} (θ·P(p) + γ − D_t(p))²                       (12)
    D_proxy(p) = D_t(p) if p ∈ V else θ·P(p) + γ                                  (13)

Prior kinds (``WS/priors/meta.json`` ``kind``):

* ``"depth"``: the fit is done in depth space exactly as eq. (12).
* ``"disparity"`` (Depth Anything style, affine-invariant inverse depth): an affine ambiguity in
  disparity is *not* an affine ambiguity in depth, so the fit is done in disparity space against
  the tracked disparity ``1/D_t`` (same 2x2 least squares), and the aligned disparity is turned into
  depth by ``1/(θ·P + γ)``. Pixels whose aligned disparity is not positive stay invalid (0).

Cleaning (Splat-SLAM, done in the prior's own space): values above ``4×`` the mean of the valid
values and non-positive / non-finite values are dropped; the valid mask is eroded (3x3 kernel,
5 iterations, border treated as valid); the removed pixels are filled by ``cv2.inpaint``
(Navier–Stokes, radius 3). The fit uses the *eroded* prior mask only (inpainted values never enter
the fit).

Without a prior the proxy depth is the tracked depth with the high-error pixels set to 0 (invalid).

A keyframe with fewer than ``min_fit_pixels`` multi-view-consistent pixels (a short or slow clip:
the baseline is too small for the consistency test) would give the map nothing to start from.
With ``unverified_fallback`` its tracked depth is then taken on every pixel where it is positive,
as fit target and fill alike, and the result says so (``unverified``): the map starts from the
tracker's estimate and the photometric loss refines it.
All functions are pure (arrays in, arrays out).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_FIT_PIXELS = 100  # Splat-SLAM skips a frame with < 100 multi-view-valid pixels


@dataclass
class ProxyDepthConfig:
    """Proxy-depth parameters (Splat-SLAM values)."""

    outlier_factor: float = 4.0
    """drop prior values > 4x their mean (Splat-SLAM)"""
    erode_iterations: int = 5
    """3x3 erosion of the prior valid mask, 5 iterations (Splat-SLAM)"""
    inpaint_radius: float = 3.0
    """cv2.inpaint Navier-Stokes radius 3 (Splat-SLAM)"""
    min_fit_pixels: int = MIN_FIT_PIXELS
    """below this the prior is not used (tracked depth only)"""
    unverified_fallback: bool = True
    """below ``min_fit_pixels`` consistent pixels, use the tracked depth unverified on every pixel"""


@dataclass
class ProxyDepthResult:
    depth: np.ndarray
    """(H, W) float32 z-depth, 0 = invalid"""
    valid: np.ndarray
    """(H, W) bool"""
    scale: float
    """θ of eq. (12) (nan when no prior was used)"""
    shift: float
    """γ of eq. (12)"""
    residual: float
    """mean |fit residual| on the fit pixels, relative to their mean target"""
    fit_pixels: int
    used_prior: bool
    unverified: bool = False
    """the tracked depth was used without its multi-view-consistency mask (too few consistent pixels)"""


def clean_prior(prior: np.ndarray, cfg: ProxyDepthConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Clean a monocular prior (Splat-SLAM step 2): returns (inpainted prior, eroded valid mask).

    Values ≤ 0, non-finite, or > ``outlier_factor`` × mean(valid) are dropped; the valid mask is
    eroded (3x3, ``erode_iterations``) and every pixel outside it is filled by Navier–Stokes
    inpainting. The inpainting works on an 8-bit-free float image by normalising to [0, 1]
    (cv2.inpaint accepts 32-bit float single-channel input).
    """
    cfg = cfg or ProxyDepthConfig()
    p = np.asarray(prior, dtype=np.float32)
    valid = np.isfinite(p) & (p > 0)
    if not valid.any():
        return np.zeros_like(p), np.zeros(p.shape, bool)
    mean = float(p[valid].mean())
    valid &= p <= cfg.outlier_factor * mean
    if cfg.erode_iterations > 0:
        kernel = np.ones((3, 3), np.uint8)
        eroded = cv2.erode(valid.astype(np.uint8), kernel, iterations=cfg.erode_iterations,
                           borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
    else:
        eroded = valid
    if not eroded.any():
        return np.zeros_like(p), eroded
    lo, hi = float(p[eroded].min()), float(p[eroded].max())
    span = max(hi - lo, 1e-12)
    norm = np.where(eroded, (p - lo) / span, 0.0).astype(np.float32)
    hole = (~eroded).astype(np.uint8)
    if hole.any():
        filled = cv2.inpaint(norm, hole, cfg.inpaint_radius, cv2.INPAINT_NS)
        norm = np.where(eroded, norm, filled)
    out = (norm * span + lo).astype(np.float32)
    return out, eroded


def fit_scale_shift(x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, float]:
    """Weighted least-squares (θ, γ) minimising Σ w·(θ·x + γ − y)² — the solve of eq. (12).

    ``x``, ``y`` (and ``weights``) are 1-D arrays of equal length (≥ 2 distinct x values).
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    w = np.ones_like(x) if weights is None else np.asarray(weights, np.float64)
    sw = w.sum()
    if x.size < 2 or sw <= 0:
        raise ValueError(f"scale/shift fit needs >= 2 weighted samples, got {x.size}")
    a11 = (w * x * x).sum()
    a12 = (w * x).sum()
    b1 = (w * x * y).sum()
    b2 = (w * y).sum()
    det = a11 * sw - a12 * a12
    if abs(det) < 1e-12 * max(a11 * sw, 1e-300):
        raise ValueError("scale/shift fit is degenerate (prior is constant on the fit pixels)")
    theta = (b1 * sw - a12 * b2) / det
    gamma = (a11 * b2 - a12 * b1) / det
    return float(theta), float(gamma)


def proxy_depth(tracked_depth: np.ndarray, tracked_valid: np.ndarray, prior: np.ndarray | None = None,
                prior_kind: str = "depth", cfg: ProxyDepthConfig | None = None) -> ProxyDepthResult:
    """Proxy depth of one keyframe — paper eq. (12) (scale/shift fit) and eq. (13) (fill).

    ``tracked_depth`` (H, W) z-depth from tracking (0 = unknown), ``tracked_valid`` (H, W) bool
    multi-view-consistent mask, ``prior`` (H, W) monocular prior of ``prior_kind`` ``"depth"`` or
    ``"disparity"`` (resized bilinearly to the tracked resolution if it differs), or ``None``.
    """
    cfg = cfg or ProxyDepthConfig()
    d = np.asarray(tracked_depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"tracked depth must be 2-D, got shape {d.shape}")
    v = np.asarray(tracked_valid, dtype=bool) & np.isfinite(d) & (d > 0)
    if v.shape != d.shape:
        raise ValueError(f"valid mask shape {v.shape} != depth shape {d.shape}")
    unverified = bool(cfg.unverified_fallback and int(v.sum()) < cfg.min_fit_pixels)
    if unverified:
        v = np.isfinite(d) & (d > 0)
    base = np.where(v, d, 0.0).astype(np.float32)
    nan = float("nan")
    if prior is None:
        return ProxyDepthResult(base, v.copy(), nan, nan, nan, 0, False, unverified)
    if prior_kind not in ("depth", "disparity"):
        raise ValueError(f"prior kind must be 'depth' or 'disparity', got {prior_kind!r}")
    p = np.asarray(prior, dtype=np.float32)
    if p.shape != d.shape:
        p = cv2.resize(p, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_LINEAR)
    p_clean, p_valid = clean_prior(p, cfg)
    fit = v & p_valid
    n_fit = int(fit.sum())
    if n_fit < cfg.min_fit_pixels:
        return ProxyDepthResult(base, v.copy(), nan, nan, nan, n_fit, False, unverified)
    target = d[fit] if prior_kind == "depth" else 1.0 / d[fit]
    try:
        theta, gamma = fit_scale_shift(p_clean[fit], target)
    except ValueError:
        return ProxyDepthResult(base, v.copy(), nan, nan, nan, n_fit, False, unverified)
    if not (np.isfinite(theta) and np.isfinite(gamma)) or theta <= 0:
        return ProxyDepthResult(base, v.copy(), theta, gamma, nan, n_fit, False, unverified)
    aligned = theta * p_clean + gamma
    resid = float(np.abs(aligned[fit] - target).mean() / max(float(np.abs(target).mean()), 1e-12))
    if prior_kind == "disparity":
        pos = aligned > 1e-8
        fill = np.where(pos, 1.0 / np.maximum(aligned, 1e-8), 0.0)
    else:
        fill = np.where(aligned > 0, aligned, 0.0)
    out = np.where(v, d, fill).astype(np.float32)
    return ProxyDepthResult(out, out > 0, theta, gamma, resid, n_fit, True, unverified)
