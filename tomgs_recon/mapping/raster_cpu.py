"""Fast CPU rasterizer: numba forward and hand-written backward compositing behind autograd.

The EWA projection (means2d, conics, depths) is a numba kernel with a hand-written
vector-Jacobian product (:mod:`.raster_cpu_project`, checked against the torch autograd projection
of the reference backend). The per-pixel compositing -- the hot part -- is
:class:`CompositeCPU`, a ``torch.autograd.Function`` whose forward bins the visible Gaussians into
16x16 tiles (opacity-aware footprints, as gsplat: only where alpha can reach 1/255) by a counting
sort over their global depth order and composites each tile front to back
(early termination at T <= 1e-4), and whose backward walks every pixel's list back to front,
reconstructing the transmittance (3DGS), in numba kernels parallel over tiles
(:mod:`.raster_cpu_kernels`). When gradients are needed the forward records its composited
contributions (up to ``STREAM_MAX_BYTES``) and the backward reads them back. The AbsGS
|per-pixel gradient| sums come out of the same backward.

Kernels compute in float64 whatever the input dtype (results are cast back), so float32 renders
match the float64 reference to float32 rounding.
"""
from __future__ import annotations

import numpy as np
import torch

from . import raster_cpu_kernels as kern
from .raster import AbsGradBuffer, Projection, RasterConfig, RenderOutput, rasterize_with, tile_grid
from .raster_cpu_project import project_gaussians_cpu, to_np64, to_torch

PARALLEL_CHUNK = 2   # tiles per dynamic-scheduling chunk (load balance between threads)
STREAM_MAX_BYTES = 128 << 20   # largest contribution stream kept for the backward (5-10 B each)


class CompositeCPU(torch.autograd.Function):
    """(means2d, conics, opacities, colors, depths) -> (color_acc, depth_acc, alpha) images."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, valid, radius_xy, width, height,
                cfg: RasterConfig, buf: AbsGradBuffer):
        n = means2d.shape[0]
        ts = cfg.tile_size
        ntx, nty = tile_grid(width, height, ts)
        z = to_np64(depths)
        m2 = to_np64(means2d)
        P, ext = kern.pack_gaussians(m2, to_np64(conics), to_np64(opacities), to_np64(colors), z,
                                     radius_xy.cpu().numpy(), cfg.alpha_min)
        order = kern.stable_depth_order(np.flatnonzero(valid.cpu().numpy()), z)
        offsets, entries = kern.bin_gaussians(m2[:, 0], m2[:, 1], ext[:, 0], ext[:, 1], order, ts, ntx, nty)
        prm = kern.gather_entries(entries, P)
        out_c = np.empty((height, width))
        out_d = np.empty((height, width))
        out_t = np.empty((height, width))
        ends = np.empty((height, width), np.int64)
        tile_order = np.arange(ntx * nty, dtype=np.int64)
        stream = None
        if any(ctx.needs_input_grad[:5]):
            cap = kern.contribution_capacity(offsets, prm, width, height, ts, ntx)
            # float32 renders keep exp(-sigma) in float32: the backward's alphas then differ from
            # the forward's by float32 rounding (gradients ~1e-7 relative), and the stream is 5 B
            # per contribution instead of 10 (the heavy scene's forward is bound by these writes)
            pix_t = np.uint8 if ts * ts <= 256 else np.uint16
            val_t = np.float64 if means2d.dtype == torch.float64 else np.float32
            size = cap[-1] * (np.dtype(pix_t).itemsize + np.dtype(val_t).itemsize)
            if size <= STREAM_MAX_BYTES and ts * ts <= 1 << 16:
                stream = (np.empty(cap[-1], pix_t), np.empty(cap[-1], val_t))
        with kern.numba.parallel_chunksize(PARALLEL_CHUNK):
            if stream is None:
                kern.forward_tiles(offsets, prm, width, height, ts, ntx, tile_order, cfg.alpha_max,
                                   cfg.alpha_min, cfg.t_min, out_c, out_d, out_t, ends)
            else:
                stream = kern.forward_tiles_store(
                    offsets, prm, width, height, ts, ntx, tile_order, cfg.alpha_max, cfg.alpha_min,
                    cfg.t_min, out_c, out_d, out_t, ends, cap, *stream) + stream
        ctx.saved = (offsets, entries, prm, out_t, ends, tile_order, stream)
        ctx.meta = (n, width, height, ts, ntx, cfg, buf)
        dt, dev = means2d.dtype, means2d.device
        as_t = lambda a: to_torch(a, dt, dev)  # noqa: E731
        return as_t(out_c), as_t(out_d), as_t(1.0 - out_t)

    @staticmethod
    def backward(ctx, v_c, v_d, v_a):
        offsets, entries, prm, t_fin, ends, tile_order, stream = ctx.saved
        n, width, height, ts, ntx, cfg, buf = ctx.meta
        like = lambda v: np.zeros((height, width)) if v is None else to_np64(v)  # noqa: E731
        g = np.empty((entries.shape[0], 10))
        with kern.numba.parallel_chunksize(PARALLEL_CHUNK):
            if stream is None:
                kern.backward_tiles(offsets, prm, width, height, ts, ntx, tile_order, cfg.alpha_max,
                                    cfg.alpha_min, t_fin, ends, like(v_c), like(v_d), like(v_a), g)
            else:
                kern.backward_stored(offsets, prm, width, height, ts, ntx, tile_order, cfg.alpha_max,
                                     t_fin, like(v_c), like(v_d), like(v_a), *stream, g)
        gn = kern.reduce_entries(entries, g, n)
        ref = v_c if v_c is not None else (v_d if v_d is not None else v_a)
        gg = to_torch(gn, ref.dtype, ref.device)
        buf.value.add_(to_torch(gn[:, 8:10], buf.value.dtype, buf.value.device))
        buf.filled = True
        return (gg[:, 0:2], gg[:, 2:5], gg[:, 5], gg[:, 6], gg[:, 7],
                None, None, None, None, None, None)


def composite_cpu(proj: Projection, opacities: torch.Tensor, gray: torch.Tensor, width: int,
                  height: int, cfg: RasterConfig, buf: AbsGradBuffer):
    """Same contract as :func:`.raster_torch.composite_torch` -> (color_acc, depth_acc, alpha)."""
    return CompositeCPU.apply(proj.means2d, proj.conics, opacities, gray, proj.depths, proj.valid,
                              proj.radius_xy, width, height, cfg, buf)


def rasterize_cpu(means, quats, scales, opacities, gray, T_cw, K, width, height, bg,
                  cfg: RasterConfig) -> RenderOutput:
    """numba backend; same signature and outputs as :func:`.raster_torch.rasterize_torch`."""
    return rasterize_with(project_gaussians_cpu, composite_cpu, "cpu", means, quats, scales, opacities,
                          gray, T_cw, K, width, height, bg, cfg)
