"""numba kernels of the ``cpu`` rasterizer: tile binning, forward compositing, backward compositing.

All kernels work in float64 on flat numpy arrays (the torch wrapper converts). The compositing rule
is identical to :mod:`.raster_torch` (gsplat/3DGS): per pixel, front to back over the tile's
depth-sorted list, ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``, ``alpha = min(alpha_max,
o exp(-sigma))``, skip ``sigma < 0`` or ``alpha < alpha_min``, stop before ``T (1 - alpha) <= t_min``.
The backward pass walks each pixel's list back to front from the last processed entry and
reconstructs the transmittance by division, ``T_i = T_{i+1} / (1 - alpha_i)``, as 3DGS does.
Both use :func:`exp_neg` (polynomial, relative error < 1e-12) instead of libm's ``exp``: a call
cannot vectorise, the polynomial can, and it made the kernels 20 % (forward) and 30-38 %
(backward) faster at 50k Gaussians (bench/RESULTS.md).

**Numba cache.** Kernels are compiled with ``cache=True``, in the folder
:mod:`tomgs_recon.numba_cache` chooses. The first call in a fresh cache pays the JIT compile (observed 30 s on the shared
2-core machine); later processes load the cache (about 0.9 s).

**Threading.** Kernels are parallel over tiles / Gaussians (``prange``) with ``numba.get_num_threads()``
threads; see :func:`_prefer_workqueue` for the threading-layer choice. torch's libgomp workers
spin after each parallel torch op and starve these kernels on 2 cores (observed 5-10x slowdown);
set ``OMP_WAIT_POLICY=PASSIVE`` (or ``GOMP_SPINCOUNT=0``) in the environment *before torch is
imported* -- ``bench/raster.py`` does; the CLI entry point should too.
"""
from __future__ import annotations

import os

import numpy as np

from tomgs_recon.numba_cache import configure

configure(__file__)  # before the first @njit below
import numba  # noqa: E402
from numba import njit, prange  # noqa: E402


def _prefer_workqueue() -> None:
    """Use numba's ``workqueue`` threading layer unless the user chose one (NUMBA_THREADING_LAYER).

    With the ``omp`` layer, numba's and torch's separate OpenMP pools spin against each other on a
    2-core machine (observed: CPU time x2-4 and wall time x2-6 for the same kernels); ``workqueue``
    does not spin. The layer is process-wide and fixed at the first parallel launch, so this only
    takes effect if no parallel numba kernel has run yet. workqueue does not support nested or
    concurrent (multi-Python-thread) parallel launches.
    """
    if os.environ.get("NUMBA_THREADING_LAYER"):
        return
    try:
        from numba.np.ufunc import parallel as _par
        if not getattr(_par, "_is_initialized", False):
            numba.config.THREADING_LAYER = "workqueue"
    except Exception:  # pragma: no cover - numba internals moved; keep numba's default
        pass


_prefer_workqueue()


@njit(cache=True)
def bin_gaussians(mx, my, rx, ry, order, tile, ntx, nty):
    """Counting sort of the depth-ordered Gaussians ``order`` into tiles.

    A Gaussian covers the pixel centres ``[m - r, m + r]``; tile ``t`` holds pixel centres
    ``[tile*t, tile*t + tile - 1]``. Returns (offsets [ntiles+1], entries [n_isect] Gaussian ids);
    within each tile the entries keep the depth order of ``order``.
    """
    ntiles = ntx * nty
    counts = np.zeros(ntiles + 1, np.int64)
    bounds = np.empty((order.shape[0], 4), np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        x0 = max(0, int(np.ceil((mx[g] - rx[g] - (tile - 1)) / tile)))
        x1 = min(ntx - 1, int(np.floor((mx[g] + rx[g]) / tile)))
        y0 = max(0, int(np.ceil((my[g] - ry[g] - (tile - 1)) / tile)))
        y1 = min(nty - 1, int(np.floor((my[g] + ry[g]) / tile)))
        bounds[k, 0], bounds[k, 1], bounds[k, 2], bounds[k, 3] = x0, x1, y0, y1
        for ty in range(y0, y1 + 1):
            for tx in range(x0, x1 + 1):
                counts[ty * ntx + tx + 1] += 1
    offsets = np.cumsum(counts)
    fill = offsets[:-1].copy()
    entries = np.empty(offsets[-1], np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        for ty in range(bounds[k, 2], bounds[k, 3] + 1):
            for tx in range(bounds[k, 0], bounds[k, 1] + 1):
                t = ty * ntx + tx
                entries[fill[t]] = g
                fill[t] += 1
    return offsets, entries


@njit(parallel=True, cache=True, error_model="numpy")
def gather_entries(entries, mx, my, ca, cb, cc, op, col, dep, alpha_min):
    """Per-entry copies of the Gaussian parameters (contiguous per tile) -> [n_isect, 9].

    Column 8 is ``L = ln(o / alpha_min)``: ``alpha >= alpha_min`` requires ``sigma <= L``.
    """
    n = entries.shape[0]
    out = np.empty((n, 9))
    for k in prange(n):
        g = entries[k]
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = mx[g], my[g], ca[g], cb[g]
        out[k, 4], out[k, 5], out[k, 6], out[k, 7] = cc[g], op[g], col[g], dep[g]
        out[k, 8] = np.log(op[g] / alpha_min) if op[g] >= alpha_min else -1.0
    return out


# fastmath subset that keeps IEEE comparisons and summation order (no nnan/ninf/reassoc), so the
# forward and backward kernels make identical skip decisions: FMA contraction, reciprocals,
# approximate libm functions, signed-zero freedom.
FAST = {"contract", "arcp", "afn", "nsz"}


_EXP_C = 0.4965853037914095   # exp(-0.7)


@njit(cache=True, inline="always", error_model="numpy", fastmath=FAST)
def exp_neg(s):
    """exp(-s) for 0 <= s <= 5.6 (the compositing range: alpha >= alpha_min needs
    s <= ln(alpha_max / alpha_min) = 5.53): (e^-0.7 e^-t)^4 with t = s/4 - 0.7, |t| <= 0.7, e^-t by
    its degree-13 Taylor polynomial (Estrin). Relative error < 1e-12 on the range. Pure arithmetic
    (no libm call, no table), so the compositing loops can vectorise."""
    t = 0.25 * s - 0.7
    t2 = t * t
    t4 = t2 * t2
    t8 = t4 * t4
    p01 = 1.0 + t * -1.0
    p23 = 0.5 + t * -0.16666666666666666
    p45 = 0.041666666666666664 + t * -0.008333333333333333
    p67 = 0.001388888888888889 + t * -0.0001984126984126984
    p89 = 2.48015873015873e-05 + t * -2.7557319223985893e-06
    pab = 2.755731922398589e-07 + t * -2.505210838544172e-08
    pcd = 2.08767569878681e-09 + t * -1.6059043836821613e-10
    q0 = p01 + t2 * p23
    q1 = p45 + t2 * p67
    q2 = p89 + t2 * pab
    e = _EXP_C * ((q0 + t4 * q1) + t8 * (q2 + t4 * pcd))
    e2 = e * e
    return e2 * e2

MARGIN = 1e-6   # px; widens the analytic footprint so the exact per-pixel test decides


@njit(cache=True, inline="always", error_model="numpy")
def _row_span(prm, k, py):
    """Pixel-x interval of row ``py`` on which entry k can reach alpha >= alpha_min (conservative).

    Solves 0.5 a dx^2 + b dx dy + 0.5 c dy^2 <= L for dx (a > 0 for a valid conic).
    """
    mx, my, a, b, c, L = prm[k, 0], prm[k, 1], prm[k, 2], prm[k, 3], prm[k, 4], prm[k, 8]
    dy = py - my
    disc = 2.0 * a * L - (a * c - b * b) * dy * dy
    sq = np.sqrt(disc) if disc > 0.0 else 0.0
    lo = mx + (-b * dy - sq) / a - MARGIN
    hi = mx + (-b * dy + sq) / a + MARGIN
    return int(np.ceil(lo)), int(np.floor(hi))


@njit(cache=True, inline="always", error_model="numpy")
def _row_range(prm, k, y0, y1):
    """Rows [y0, y1] that entry k's footprint sigma <= L can touch (|dy| <= sqrt(2 L a / det))."""
    a, b, c, L = prm[k, 2], prm[k, 3], prm[k, 4], prm[k, 8]
    hy = np.sqrt(2.0 * L * a / (a * c - b * b)) + MARGIN
    return max(y0, int(np.ceil(prm[k, 1] - hy))), min(y1, int(np.floor(prm[k, 1] + hy)))


@njit(cache=True, inline="always", error_model="numpy")
def _tile_box(t, ntx, tile, width, height):
    """Pixel box [x0, x1] x [y0, y1] (inclusive) of tile ``t`` in a row-major grid ``ntx`` wide."""
    x0 = (t % ntx) * tile
    y0 = (t // ntx) * tile
    return x0, y0, min(x0 + tile, width) - 1, min(y0 + tile, height) - 1


@njit(parallel=True, cache=True, error_model="numpy", fastmath=FAST)
def forward_tiles(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min, t_min,
                  out_c, out_d, out_t, out_end):
    """Front-to-back compositing (3DGS eq. (3)) per tile; writes colour, depth, T and list end.

    Entries are visited in depth order and each is splatted onto the pixels of its analytic
    footprint inside the tile (per-row x interval), which keeps every pixel's depth order while
    skipping the entries that cannot touch it. Each row first computes the alphas of its span in a
    branch-free loop (vectorised, :func:`exp_neg`), then updates the pixels. ``out_end`` = index of the entry that terminated the pixel (not composited), or
    the tile's list end.
    """
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        x0, y0, x1, y1 = _tile_box(t, ntx, tile, width, height)
        s = offsets[t]
        e = offsets[t + 1]
        T = np.ones(tile * tile)
        C = np.zeros(tile * tile)
        D = np.zeros(tile * tile)
        end = np.full(tile * tile, e, np.int64)
        abuf = np.empty(tile)
        left = (x1 - x0 + 1) * (y1 - y0 + 1)
        for k in range(s, e):
            if left == 0:
                break
            if prm[k, 8] < 0.0:
                continue
            mx, my, ha, b, hc, op, col, dep = (prm[k, 0], prm[k, 1], 0.5 * prm[k, 2], prm[k, 3],
                                               0.5 * prm[k, 4], prm[k, 5], prm[k, 6], prm[k, 7])
            ya, yb = _row_range(prm, k, y0, y1)
            for py in range(ya, yb + 1):
                xa, xb = _row_span(prm, k, py)
                dy = py - my
                bdy = b * dy
                q = hc * dy * dy
                base = (py - y0) * tile - x0
                pa = max(x0, xa)
                pb = min(x1, xb) + 1
                for px in range(pa, pb):          # branch-free: vectorises
                    dx = px - mx
                    sig = dx * (ha * dx + bdy) + q
                    av = min(alpha_max, op * exp_neg(max(sig, 0.0)))
                    abuf[px - pa] = av if sig >= 0.0 else 0.0
                for px in range(pa, pb):
                    j = base + px
                    a = abuf[px - pa]
                    if a < alpha_min or end[j] != e:
                        continue
                    tj = T[j]
                    nt = tj * (1.0 - a)
                    if nt <= t_min:
                        end[j] = k
                        left -= 1
                        continue
                    w = a * tj
                    C[j] += w * col
                    D[j] += w * dep
                    T[j] = nt
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                j = (py - y0) * tile + px - x0
                out_c[py, px] = C[j]
                out_d[py, px] = D[j]
                out_t[py, px] = T[j]
                out_end[py, px] = end[j]


@njit(parallel=True, cache=True, error_model="numpy", fastmath=FAST)
def backward_tiles(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min,
                   t_fin, ends, v_c, v_d, v_a, g):
    """Back-to-front gradient per tile; writes per-entry gradients into ``g`` [n_isect, 10].

    Entries are visited in reverse depth order over the same footprints as the forward pass; each
    pixel only takes entries before its ``ends`` index and reconstructs the transmittance in front
    of entry i as ``T_i = T_{i+1} / (1 - alpha_i)`` (3DGS). Columns of ``g``: d/d mean_x, mean_y,
    conic a, b, c, opacity, colour, depth, then |d/d mean_x|, |d/d mean_y| summed per pixel (AbsGS).
    Each tile is handled by one thread, so per-entry writes are race-free.
    """
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        x0, y0, x1, y1 = _tile_box(t, ntx, tile, width, height)
        s = offsets[t]
        e = offsets[t + 1]
        nn = tile * tile
        T = np.ones(nn)
        VC = np.zeros(nn)
        VD = np.zeros(nn)
        VA = np.zeros(nn)
        EN = np.zeros(nn, np.int64)
        bc = np.zeros(nn)
        bd = np.zeros(nn)
        gbuf = np.empty(tile)
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                j = (py - y0) * tile + px - x0
                T[j] = t_fin[py, px]
                VC[j] = v_c[py, px]
                VD[j] = v_d[py, px]
                VA[j] = v_a[py, px] * t_fin[py, px]
                EN[j] = ends[py, px]
        for k in range(e - 1, s - 1, -1):
            if prm[k, 8] < 0.0:
                g[k, :] = 0.0                # g is not zeroed beforehand: every entry writes its row
                continue
            mx, my, ca, cb, cc, op, col, dep = (prm[k, 0], prm[k, 1], prm[k, 2], prm[k, 3], prm[k, 4],
                                                prm[k, 5], prm[k, 6], prm[k, 7])
            g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = g9 = 0.0
            ya, yb = _row_range(prm, k, y0, y1)
            for py in range(ya, yb + 1):
                xa, xb = _row_span(prm, k, py)
                dy = py - my
                bdy = cb * dy
                q = 0.5 * cc * dy * dy
                ha = 0.5 * ca
                base = (py - y0) * tile - x0
                pa = max(x0, xa)
                pb = min(x1, xb) + 1
                for px in range(pa, pb):          # branch-free: vectorises
                    dx = px - mx
                    sig = dx * (ha * dx + bdy) + q
                    gv = exp_neg(max(sig, 0.0))
                    gbuf[px - pa] = gv if sig >= 0.0 else 0.0
                for px in range(pa, pb):
                    j = base + px
                    gk = gbuf[px - pa]
                    raw = op * gk
                    a = min(alpha_max, raw)
                    if a < alpha_min or k >= EN[j]:
                        continue
                    dx = px - mx
                    inv = 1.0 / (1.0 - a)
                    Tk = T[j] * inv                  # transmittance in front of entry k
                    T[j] = Tk
                    w = a * Tk
                    vc = VC[j]
                    vd = VD[j]
                    g6 += w * vc
                    g7 += w * vd
                    v_alpha = vc * (col * Tk - bc[j] * inv) + vd * (dep * Tk - bd[j] * inv) + VA[j] * inv
                    bc[j] += col * w
                    bd[j] += dep * w
                    if raw <= alpha_max:             # no gradient through the clamp
                        g5 += gk * v_alpha
                        v_sig = -raw * v_alpha
                        g2 += v_sig * 0.5 * dx * dx
                        g3 += v_sig * dx * dy
                        g4 += v_sig * 0.5 * dy * dy
                        gmx = -v_sig * (ca * dx + cb * dy)
                        gmy = -v_sig * (cc * dy + cb * dx)
                        g0 += gmx
                        g1 += gmy
                        g8 += abs(gmx)
                        g9 += abs(gmy)
            g[k, 0], g[k, 1], g[k, 2], g[k, 3], g[k, 4] = g0, g1, g2, g3, g4
            g[k, 5], g[k, 6], g[k, 7], g[k, 8], g[k, 9] = g5, g6, g7, g8, g9


@njit(cache=True)
def reduce_entries(entries, g, n):
    """Sum per-entry gradients [n_isect, 10] into per-Gaussian gradients [n, 10]."""
    out = np.zeros((n, g.shape[1]))
    for k in range(entries.shape[0]):
        gi = entries[k]
        for j in range(g.shape[1]):
            out[gi, j] += g[k, j]
    return out
