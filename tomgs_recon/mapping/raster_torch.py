"""Pure-PyTorch reference rasterizer: clear rather than fast, used to validate the other backends.

Per 16x16 tile, every Gaussian whose screen box touches the tile is evaluated densely against the
tile's 256 pixels ([256, n] alpha matrix), sorted by camera depth, and composited with a cumulative
product of (1 - alpha) -- 3DGS eq. (3). Autograd provides every gradient.

**absgrad.** The per-pixel contribution to d loss / d mean2d is needed before it is summed over
pixels. :class:`_PairMeans` is an identity-like autograd function that hands each (pixel, Gaussian)
pair its own copy of the 2-D mean; its backward receives the per-pair gradients [256, n, 2], adds
their sum to ``means2d.grad`` (signed gradient) and their absolute values to the AbsGS buffer. The
conic, opacity, colour and depth paths use the per-Gaussian tensors directly, exactly as gsplat's
backward does.
"""
from __future__ import annotations

import torch

from .raster import (AbsGradBuffer, Projection, RasterConfig, RenderOutput,
                     project_gaussians, rasterize_with, tile_grid)


class _PairMeans(torch.autograd.Function):
    """Forward: means2d[ids] broadcast to [P, n, 2]. Backward: sum (signed) + |.| sum (AbsGS buffer)."""

    @staticmethod
    def forward(ctx, means2d, ids, npix, buf):
        ctx.save_for_backward(ids)
        ctx.n = means2d.shape[0]
        ctx.buf = buf
        return means2d[ids].unsqueeze(0).expand(npix, -1, -1).clone()

    @staticmethod
    def backward(ctx, g):
        (ids,) = ctx.saved_tensors
        out = torch.zeros((ctx.n, 2), dtype=g.dtype, device=g.device)
        out.index_add_(0, ids, g.sum(0))
        ctx.buf.add_(ids, g.abs().sum(0))
        return out, None, None, None


def alpha_blend(sigma: torch.Tensor, opac: torch.Tensor, cfg: RasterConfig) -> torch.Tensor:
    """3DGS eq. (4) times opacity: alpha = min(alpha_max, o exp(-sigma)), sigma = d^T Sigma2^-1 d / 2;
    contributions below alpha_min (or with sigma < 0) are skipped (set to 0)."""
    a = torch.clamp(opac * torch.exp(-sigma), max=cfg.alpha_max)
    keep = (sigma >= 0) & (a >= cfg.alpha_min)
    return torch.where(keep, a, torch.zeros_like(a))


def composite_front_to_back(alpha: torch.Tensor, cfg: RasterConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """3DGS eq. (3): weights w_i = alpha_i prod_{j<i}(1 - alpha_j) along dim 1 (depth order).

    Compositing stops *before* the Gaussian whose inclusion would bring the transmittance to
    <= t_min (gsplat/3DGS early termination). Returns (weights [P,n], final transmittance [P]).
    """
    one_m = 1.0 - alpha
    with torch.no_grad():
        alive = torch.cumprod(one_m, dim=1) > cfg.t_min   # a prefix: T is non-increasing
    one_m = torch.where(alive, one_m, torch.ones_like(one_m))
    t_incl = torch.cumprod(one_m, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    w = torch.where(alive, alpha * t_excl, torch.zeros_like(alpha))
    return w, t_incl[:, -1]


def _render_tile(proj: Projection, ids: torch.Tensor, opac: torch.Tensor, gray: torch.Tensor,
                 px: torch.Tensor, py: torch.Tensor, cfg: RasterConfig, buf: AbsGradBuffer):
    """Dense compositing of the depth-sorted Gaussians ``ids`` over the tile pixels (px, py)."""
    m = _PairMeans.apply(proj.means2d, ids, px.shape[0], buf)           # [P, n, 2]
    dx = px[:, None] - m[..., 0]
    dy = py[:, None] - m[..., 1]
    con = proj.conics[ids]
    sigma = 0.5 * (con[:, 0] * dx * dx + con[:, 2] * dy * dy) + con[:, 1] * dx * dy
    alpha = alpha_blend(sigma, opac[ids], cfg)
    w, t_final = composite_front_to_back(alpha, cfg)
    return w @ gray[ids], w @ proj.depths[ids], 1.0 - t_final


def composite_torch(proj: Projection, opacities: torch.Tensor, gray: torch.Tensor, width: int,
                    height: int, cfg: RasterConfig, buf: AbsGradBuffer):
    """Tile-binned, depth-sorted compositing of projected Gaussians -> (color_acc, depth_acc, alpha)."""
    ts = cfg.tile_size
    ntx, nty = tile_grid(width, height, ts)
    vis = torch.nonzero(proj.valid).squeeze(1)
    order = torch.argsort(proj.depths.detach()[vis], stable=True)
    ids_sorted = vis[order]
    m2 = proj.means2d.detach()[ids_sorted]
    r = proj.radius_xy[ids_sorted].to(m2.dtype)
    lo, hi = m2 - r, m2 + r                                            # boxes of pixel centres
    dt, dev = proj.means2d.dtype, proj.means2d.device
    local = torch.arange(ts, dtype=dt, device=dev)
    ly, lx = torch.meshgrid(local, local, indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    zero = torch.zeros(ts * ts, dtype=dt, device=dev)
    rows_c, rows_d, rows_a = [], [], []
    for ty in range(nty):
        y0 = ty * ts
        in_y = (hi[:, 1] >= y0) & (lo[:, 1] <= y0 + ts - 1)
        tiles_c, tiles_d, tiles_a = [], [], []
        for tx in range(ntx):
            x0 = tx * ts
            sel = ids_sorted[in_y & (hi[:, 0] >= x0) & (lo[:, 0] <= x0 + ts - 1)]
            if sel.numel() == 0:
                tiles_c.append(zero), tiles_d.append(zero), tiles_a.append(zero)
                continue
            c, d, a = _render_tile(proj, sel, opacities, gray, lx + x0, ly + y0, cfg, buf)
            tiles_c.append(c), tiles_d.append(d), tiles_a.append(a)
        rows_c.append(torch.stack(tiles_c)), rows_d.append(torch.stack(tiles_d))
        rows_a.append(torch.stack(tiles_a))

    def assemble(rows):
        t = torch.stack(rows).reshape(nty, ntx, ts, ts).permute(0, 2, 1, 3)
        return t.reshape(nty * ts, ntx * ts)[:height, :width]

    return assemble(rows_c), assemble(rows_d), assemble(rows_a)


def rasterize_torch(means, quats, scales, opacities, gray, T_cw, K, width, height, bg,
                    cfg: RasterConfig) -> RenderOutput:
    """Reference backend (see module docstring); same signature as the other backends."""
    return rasterize_with(project_gaussians, composite_torch, "torch", means, quats, scales, opacities,
                          gray, T_cw, K, width, height, bg, cfg)
