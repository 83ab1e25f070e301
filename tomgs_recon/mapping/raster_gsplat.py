"""GPU backend: ``gsplat.rasterization`` with the conventions of the torch/cpu backends.

Call: ``gsplat.rasterization(means, quats, scales, opacities, colors=gray[:, None], viewmats=T_cw[None],
Ks=K'[None], width, height, render_mode="RGB+ED", absgrad=True, packed=False, eps2d, near_plane,
far_plane, tile_size)`` (docs/splatting.md §2). Conversions:

* pixel centres: gsplat puts them at +0.5, so ``K' = K`` with ``cx + 0.5, cy + 0.5``; the returned
  ``means2d`` is ``meta["means2d"][0] - 0.5`` (gradients are unchanged by the shift).
* the background is blended here (``gray = color + (1 - alpha) bg``) exactly as in the other
  backends, so ``bg`` may be a tensor with a gradient; ``depth_acc = depth * alpha``.
* ``absgrad()`` returns gsplat's ``meta["means2d"].absgrad`` (set by its backward; gsplat
  overwrites it on each backward, where the torch/cpu backends accumulate).
* ``radii`` = max over gsplat's per-axis radii (``[C, N, 2]`` in gsplat >= 1.5).
* gsplat computes in float32; inputs are cast and outputs cast back.

gsplat is an optional extra (``pip install "tomgs[gpu]"``) and is imported only when this backend
is used. Its compiled constants (alpha clamp 0.999, skip below 1/255, stop at T <= 1e-4, 3.33 sigma
radius) equal :class:`.raster.RasterConfig`'s defaults; other values are refused.
"""
from __future__ import annotations

import torch

from tomgs_recon.errors import InputError

from .raster import RasterConfig, RenderOutput


def _import_gsplat():
    if not torch.cuda.is_available():
        raise InputError("rasterize: backend 'gsplat' needs CUDA (torch.cuda.is_available() is False); "
                         "use backend='cpu'")
    try:
        import gsplat
    except ImportError as exc:
        raise InputError(f"rasterize: backend 'gsplat' needs the gsplat package "
                         f"(pip install 'tomgs[gpu]'): {exc}") from exc
    return gsplat


def rasterize_gsplat(means, quats, scales, opacities, gray, T_cw, K, width, height, bg,
                     cfg: RasterConfig) -> RenderOutput:
    """gsplat backend; same signature and outputs as the torch/cpu backends (CUDA tensors)."""
    gsplat = _import_gsplat()
    if means.device.type != "cuda":
        raise InputError(f"rasterize: backend 'gsplat' needs CUDA tensors, got means on {means.device}")
    ref = RasterConfig(eps2d=cfg.eps2d, near_plane=cfg.near_plane, far_plane=cfg.far_plane,
                       tile_size=cfg.tile_size)
    if cfg != ref:
        raise InputError("rasterize: backend 'gsplat' supports only eps2d, near/far plane and tile size "
                         "changes in RasterConfig (its other constants are compiled in)")
    dt = means.dtype
    f32 = lambda x: x.to(torch.float32)  # noqa: E731
    Kg = K.detach().to(torch.float32).clone()
    Kg[0, 2] += 0.5
    Kg[1, 2] += 0.5
    n = means.shape[0]
    if n == 0:
        z = torch.zeros((height, width), dtype=dt, device=means.device)
        return RenderOutput(gray=z + bg, depth=z, alpha=z, depth_acc=z,
                            means2d=torch.zeros((0, 2), dtype=dt, device=means.device),
                            radii=torch.zeros(0, dtype=torch.int32, device=means.device), backend="gsplat")
    colors, alphas, meta = gsplat.rasterization(
        f32(means), f32(quats), f32(scales), f32(opacities), f32(gray)[:, None],
        T_cw.detach().to(torch.float32)[None], Kg[None], width, height,
        near_plane=cfg.near_plane, far_plane=cfg.far_plane, eps2d=cfg.eps2d, tile_size=cfg.tile_size,
        packed=False, absgrad=True, render_mode="RGB+ED", sh_degree=None)
    m2_raw = meta["means2d"]                     # [1, N, 2], gsplat pixel coordinates
    if m2_raw.requires_grad:
        m2_raw.retain_grad()
    means2d = (m2_raw[0] - 0.5).to(dt)
    if means2d.requires_grad:
        means2d.retain_grad()
    alpha = alphas[0, ..., 0].to(dt)
    color = colors[0, ..., 0].to(dt)
    depth = colors[0, ..., 1].to(dt)
    radii = meta["radii"][0]
    if radii.ndim == 2:
        radii = radii.max(dim=-1).values
    radii = radii.to(torch.int32)

    def absgrad() -> torch.Tensor:
        ag = getattr(m2_raw, "absgrad", None)
        if ag is None:
            return torch.zeros((n, 2), dtype=dt, device=means.device)
        return ag[0].to(dt)

    return RenderOutput(gray=color + (1.0 - alpha) * bg, depth=depth, alpha=alpha, depth_acc=depth * alpha,
                        means2d=means2d, radii=radii, backend="gsplat", _absgrad=absgrad)
