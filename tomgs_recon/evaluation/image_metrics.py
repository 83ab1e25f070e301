"""Image quality metrics on gray images in [0, 1] (MonoGS / 3DGS evaluation conventions).

* PSNR = 20·log10(1/√MSE), data range 1 (optionally over a mask).
* SSIM with an 11x11 Gaussian window, σ = 1.5, C1 = 0.01², C2 = 0.03², data range 1; the
  statistics are filtered with zero padding of ``window // 2`` and the SSIM map is averaged, as
  the 3DGS / MonoGS ``ssim`` does.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import correlate1d

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1]; ``inf`` for identical images."""
    a = np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"psnr: shape mismatch {a.shape} vs {b.shape}")
    d2 = (a - b) ** 2
    mse = float(d2[mask.astype(bool)].mean()) if mask is not None else float(d2.mean())
    return float("inf") if mse == 0 else float(-10.0 * np.log10(mse))


def gaussian_window_1d(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x ** 2) / (2 * sigma ** 2))
    return g / g.sum()


def _blur(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    y = correlate1d(x, g, axis=0, mode="constant", cval=0.0)
    return correlate1d(y, g, axis=1, mode="constant", cval=0.0)


def ssim_map(img: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-pixel SSIM (11x11 Gaussian, σ 1.5, zero padding as the 3DGS/MonoGS ``ssim``)."""
    a = np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"ssim: shape mismatch {a.shape} vs {b.shape}")
    g = gaussian_window_1d()
    mu_a, mu_b = _blur(a, g), _blur(b, g)
    s_aa = _blur(a * a, g) - mu_a ** 2
    s_bb = _blur(b * b, g) - mu_b ** 2
    s_ab = _blur(a * b, g) - mu_a * mu_b
    num = (2 * mu_a * mu_b + SSIM_C1) * (2 * s_ab + SSIM_C2)
    den = (mu_a ** 2 + mu_b ** 2 + SSIM_C1) * (s_aa + s_bb + SSIM_C2)
    return num / den


def ssim(img: np.ndarray, ref: np.ndarray) -> float:
    """Mean SSIM of two gray images in [0, 1]."""
    return float(ssim_map(img, ref).mean())
