"""Mapping losses: paper eq. (11), differentiable SSIM, MonoGS isotropic regulariser.

SSIM follows MonoGS/graphdeco ``loss_utils.ssim``: 11x11 Gaussian window with σ = 1.5, constants
C1 = 0.01², C2 = 0.03² (data range 1), zero padding of half the window ("same" size), mean over
pixels. The window is separable; on CPU it runs as OpenCV's ``sepFilter2D`` behind an autograd
function (:class:`_SepBlurCPU`), elsewhere as two grouped torch convolutions.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


@lru_cache(maxsize=4)
def _gauss_1d(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2.0
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    return g / g.sum()


class _SepBlurCPU(torch.autograd.Function):
    """Separable zero-padded "same" blur of CPU images [B,C,H,W] with OpenCV.

    The operator is linear and, with a symmetric window and zero padding, self-adjoint, so the
    backward pass is the same blur of the incoming gradient. OpenCV's SIMD filter is ~15x faster
    than torch's grouped ``conv2d`` on one CPU thread at 320x256 (bench/RESULTS.md, mapping speed).
    """

    @staticmethod
    def forward(ctx, x, g):
        ctx.g = g
        return _sep_filter(x, g)

    @staticmethod
    def backward(ctx, v):
        return _sep_filter(v.contiguous(), ctx.g), None


def _sep_filter(x: torch.Tensor, g: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(_sep_filter_np(x.detach().numpy(), g))


def _blur(x: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """Separable Gaussian filter of every channel of x [B,C,H,W], zero padding (same output size)."""
    if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64):
        return _SepBlurCPU.apply(x.contiguous(), _gauss_1d(size, sigma).numpy())
    c = x.shape[1]
    g = _gauss_1d(size, sigma).to(device=x.device, dtype=x.dtype)
    pad = size // 2
    x = F.conv2d(x, g.view(1, 1, 1, size).expand(c, 1, 1, size), padding=(0, pad), groups=c)
    return F.conv2d(x, g.view(1, 1, size, 1).expand(c, 1, size, 1), padding=(pad, 0), groups=c)


class _SSIMCPU(torch.autograd.Function):
    """Per-pixel SSIM of CPU images x [B,H,W] (differentiable) and a constant target y, with the
    gradient written out: the moments' blurs on OpenCV and the few products in numpy, where torch's
    autograd runs some forty small tensor operations per image (bench/RESULTS.md, mapping speed).

    With A1 = 2 mx my + C1, A2 = 2 sxy + C2, B1 = mx² + my² + C1, B2 = sxx + syy + C2 and
    S = A1 A2 / (B1 B2), in terms of the blurred moments mx = G*x, mxx = G*x², mxy = G*xy:
    dS/dmx = S (2 my / A1 - 2 my / A2 - 2 mx / B1 + 2 mx / B2), dS/dmxx = -S / B2,
    dS/dmxy = 2 S / A2; G is self-adjoint (zero padding, symmetric window), so for an incoming
    gradient v: dL/dx = G*(v dS/dmx) + 2 x G*(v dS/dmxx) + y G*(v dS/dmxy)."""

    @staticmethod
    def forward(ctx, x, y, g):
        xa, ya = x.detach().numpy(), y.detach().numpy()
        m = _sep_filter_np(np.stack([xa, ya, xa * xa, ya * ya, xa * ya], 1), g)
        mx, my = m[:, 0], m[:, 1]
        a1 = 2 * mx * my + SSIM_C1
        a2 = 2 * (m[:, 4] - mx * my) + SSIM_C2
        b1 = mx * mx + my * my + SSIM_C1
        b2 = (m[:, 2] - mx * mx) + (m[:, 3] - my * my) + SSIM_C2
        out = (a1 * a2) / (b1 * b2)
        ctx.save = (xa, ya, mx, my, a1, a2, b1, b2, out, g)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, v):
        xa, ya, mx, my, a1, a2, b1, b2, out, g = ctx.save
        vs = v.detach().numpy() * out
        d = np.stack([vs * (2 * my / a1 - 2 * my / a2 - 2 * mx / b1 + 2 * mx / b2), -vs / b2, 2 * vs / a2], 1)
        d = _sep_filter_np(d, g)
        return torch.from_numpy(d[:, 0] + 2 * xa * d[:, 1] + ya * d[:, 2]), None, None


def _sep_filter_np(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    flat = np.ascontiguousarray(a).reshape(-1, a.shape[-2], a.shape[-1])
    out = np.empty_like(flat)
    k = g.astype(flat.dtype)
    for i in range(flat.shape[0]):
        cv2.sepFilter2D(flat[i], -1, k, k, dst=out[i], borderType=cv2.BORDER_CONSTANT)
    return out.reshape(a.shape)


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel SSIM of two images [H,W] or [B,H,W] (values in [0,1]); same shape as the input."""
    squeeze = a.dim() == 2
    if a.device.type == "cpu" and b.device.type == "cpu" and not b.requires_grad:
        x = (a[None] if squeeze else a).float().contiguous()
        y = (b[None] if squeeze else b).float().contiguous()
        out = _SSIMCPU.apply(x, y, _gauss_1d(window, sigma).numpy())
        return out[0] if squeeze else out
    x = (a[None] if squeeze else a)[:, None].float()
    y = (b[None] if squeeze else b)[:, None].float()
    # one grouped convolution for the five moments (x, y, x², y², xy)
    m = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), window, sigma)
    mu_x, mu_y = m[:, 0:1], m[:, 1:2]
    sxx = m[:, 2:3] - mu_x ** 2
    syy = m[:, 3:4] - mu_y ** 2
    sxy = m[:, 4:5] - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sxx + syy + SSIM_C2)
    out = (num / den)[:, 0]
    return out[0] if squeeze else out


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM (11x11 Gaussian window, σ 1.5, C1 = 0.01², C2 = 0.03²), differentiable."""
    return ssim_map(a, b).mean()


@dataclass
class LossWeights:
    """Weights of eq. (11) and the regulariser."""

    lambda_ssim: float = 0.2
    """eq. (11): (1 − 0.2)·L1 + 0.2·(1 − SSIM) on gray (paper)"""
    lambda_depth: float = 0.2
    """eq. (11): + 0.2·L1 depth vs proxy depth (paper; Splat-SLAM 0.2)"""
    lambda_iso: float = 10.0
    """MonoGS isotropic regulariser weight (×10 during mapping)"""


def mapping_loss(render_gray: torch.Tensor, render_depth: torch.Tensor, gt_gray: torch.Tensor,
                 proxy_depth: torch.Tensor, depth_valid: torch.Tensor,
                 w: LossWeights | None = None,
                 pixel_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Paper eq. (11) for one view.

    ``L = (1 − λ)·|I − Î|₁ + λ·(1 − SSIM(I, Î)) + λ_d·|D − D̂|₁`` with λ = λ_d = 0.2; the L1 terms
    are means over pixels, the depth term over ``depth_valid`` pixels of the proxy depth only.
    ``pixel_mask`` (bool [H,W], the workspace's static mask) restricts the photometric terms to
    usable pixels (e.g. not the vehicle's hood). Returns the loss and its parts (floats) for logging.
    """
    w = w or LossWeights()
    if pixel_mask is None:
        l1 = (render_gray - gt_gray).abs().mean()
        s = ssim(render_gray, gt_gray)
    else:
        m = pixel_mask.to(render_gray.dtype)
        n_px = m.sum().clamp_min(1.0)
        l1 = ((render_gray - gt_gray).abs() * m).sum() / n_px
        s = (ssim_map(render_gray, gt_gray) * m).sum() / n_px
    loss = (1.0 - w.lambda_ssim) * l1 + w.lambda_ssim * (1.0 - s)
    n_valid = depth_valid.sum()
    if n_valid > 0 and w.lambda_depth > 0:
        ld = ((render_depth - proxy_depth).abs() * depth_valid).sum() / n_valid
    else:
        ld = render_gray.new_zeros(())
    loss = loss + w.lambda_depth * ld
    return loss, {"l1": float(l1.detach()), "ssim": float(s.detach()), "depth_l1": float(ld.detach())}


def isotropic_loss(log_scales: torch.Tensor) -> torch.Tensor:
    """MonoGS isotropic regulariser: mean |s − mean(s)| over Gaussians and axes (s = exp(log_scales)).

    Multiply by ``LossWeights.lambda_iso`` (10 in MonoGS/Splat-SLAM mapping, 0 in refinement).
    """
    if log_scales.numel() == 0:
        return log_scales.new_zeros(())
    s = torch.exp(log_scales)
    return (s - s.mean(dim=1, keepdim=True)).abs().mean()


def map_alone_l1(gray: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Mean |g·render + o − target| of the map's own render (no appearance terms), with the global
    gain g and offset o fitted by least squares: how well the map alone, as the PLY holds it,
    explains a view up to its exposure (the training-view side of ``tomgs eval``'s ``psnr_ply``)."""
    with torch.no_grad():
        x, y = gray.detach().reshape(-1).double(), target.reshape(-1).double()
        if mask is not None:
            m = mask.reshape(-1)
            x, y = x[m], y[m]
        if x.numel() < 2:
            return 0.0
        xm, ym = x.mean(), y.mean()
        var = ((x - xm) ** 2).mean()
        g = ((x - xm) * (y - ym)).mean() / var if var > 1e-12 else x.new_zeros(())
        return float((g * (x - xm) + ym - y).abs().mean())
