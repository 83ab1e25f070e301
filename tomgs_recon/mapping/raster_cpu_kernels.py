"""numba kernels of the ``cpu`` rasterizer: tile binning, forward compositing, backward compositing.

All kernels work in float64 on flat numpy arrays (the torch wrapper converts). The compositing rule
is identical to :mod:`.raster_torch` (gsplat/3DGS): per pixel, front to back over the tile's
depth-sorted list, ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``, ``alpha = min(alpha_max,
o exp(-sigma))``, skip ``sigma < 0`` or ``alpha < alpha_min``, stop before ``T (1 - alpha) <= t_min``.
The backward pass walks each pixel's list back to front from the last processed entry and
reconstructs the transmittance by division, ``T_i = T_{i+1} / (1 - alpha_i)``, as 3DGS does.
When the caller needs gradients, the forward also records every composited contribution (pixel
index, exp(-sigma)) per entry, and the backward (:func:`backward_stored`) walks those instead of
recomputing footprints, exp and skip tests: the same sums in the same order. At 50k Gaussians the
backward takes 30-45 % less CPU and the forward 15-35 % more (the writes), 10 bytes per
contribution (:func:`backward_tiles` is the recomputing fallback).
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


MARGIN = 1e-6   # px; widens the analytic footprint so the exact per-pixel test decides


@njit(parallel=True, cache=True, error_model="numpy")
def pack_gaussians(m2, con, op, col, dep, rxy, alpha_min):
    """Per-Gaussian parameter rows [n, 9] (u, v, conic a, b, c, opacity, colour, depth, L) and
    footprint half-extents [n, 2] (x, y; -1 = no footprint).

    ``L = ln(o / alpha_min)``: ``alpha >= alpha_min`` requires ``sigma <= L`` (-1 when o < alpha_min:
    the Gaussian can never contribute). Opacity-aware extents (as gsplat): that ellipse's
    half-widths are ``sqrt(2 L Sigma_xx)`` and ``sqrt(2 L Sigma_yy)`` (``Sigma`` = inverse conic),
    widened by MARGIN and capped by the projection radius ``rxy`` (0 = culled).
    """
    n = m2.shape[0]
    out = np.empty((n, 9))
    ext = np.empty((n, 2))
    for g in prange(n):
        a, b, c = con[g, 0], con[g, 1], con[g, 2]
        L = np.log(op[g] / alpha_min) if op[g] >= alpha_min else -1.0
        out[g, 0], out[g, 1] = m2[g, 0], m2[g, 1]
        out[g, 2], out[g, 3], out[g, 4] = a, b, c
        out[g, 5], out[g, 6], out[g, 7], out[g, 8] = op[g], col[g], dep[g], L
        if L < 0.0 or rxy[g, 0] <= 0:
            ext[g, 0] = ext[g, 1] = -1.0
        else:
            q = 2.0 * L / (a * c - b * b)
            ext[g, 0] = min(np.sqrt(q * c) + MARGIN, rxy[g, 0])
            ext[g, 1] = min(np.sqrt(q * a) + MARGIN, rxy[g, 1])
    return out, ext


@njit(cache=True, inline="always", error_model="numpy")
def _tile_span(lo, hi, tile, nt):
    """Tiles [t0, t1] (clipped to [0, nt-1]) whose pixel centres meet the real interval [lo, hi]."""
    return max(0, int(np.ceil((lo - (tile - 1)) / tile))), min(nt - 1, int(np.floor(hi / tile)))


@njit(cache=True, error_model="numpy")
def bin_gaussians(mx, my, hx, hy, order, tile, ntx, nty):
    """Counting sort of the depth-ordered Gaussians ``order`` into tiles.

    A Gaussian covers the pixel centres in ``[m - h, m + h]`` per axis (the half-extents of
    :func:`pack_gaussians`; none when negative); tile ``t`` holds pixel centres ``[tile*t, tile*t +
    tile - 1]``. Returns (offsets [ntiles+1], entries [n_isect] Gaussian ids); within each tile the
    entries keep the depth order of ``order``.
    """
    ntiles = ntx * nty
    counts = np.zeros(ntiles + 1, np.int64)
    bounds = np.empty((order.shape[0], 4), np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        if hx[g] < 0.0:
            bounds[k, 0], bounds[k, 1], bounds[k, 2], bounds[k, 3] = 0, -1, 0, -1
            continue
        x0, x1 = _tile_span(mx[g] - hx[g], mx[g] + hx[g], tile, ntx)
        y0, y1 = _tile_span(my[g] - hy[g], my[g] + hy[g], tile, nty)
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


@njit(parallel=True, cache=True)
def gather_entries(entries, P):
    """Per-entry copies of the Gaussian rows ``P`` [n, 9] (contiguous per tile) -> [n_isect, 9]."""
    n = entries.shape[0]
    out = np.empty((n, P.shape[1]))
    for k in prange(n):
        g = entries[k]
        for j in range(P.shape[1]):
            out[k, j] = P[g, j]
    return out


@njit(cache=True)
def _sort_ties_by_index(order, z):
    n = order.shape[0]
    i = 0
    while i < n:
        j = i + 1
        zi = z[order[i]]
        while j < n and z[order[j]] == zi:
            j += 1
        if j - i > 1:
            order[i:j] = np.sort(order[i:j])
        i = j
    return order


def stable_depth_order(vis, z):
    """``vis`` (increasing ids) sorted by ``z`` ascending, ties by id: a stable argsort of ``z[vis]``.

    numpy's default (SIMD, unstable) quicksort is about 3x faster than its stable sort at 50k; the
    rare runs of equal depths are then put in id order.
    """
    return _sort_ties_by_index(vis[np.argsort(z[vis])].astype(np.int64), z)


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


@njit(cache=True, inline="always", error_model="numpy")
def _col_range(prm, k, x0, x1):
    """Columns [x0, x1] that entry k's footprint sigma <= L can touch (|dx| <= sqrt(2 L c / det))."""
    a, b, c, L = prm[k, 2], prm[k, 3], prm[k, 4], prm[k, 8]
    hx = np.sqrt(2.0 * L * c / (a * c - b * b)) + MARGIN
    return max(x0, int(np.ceil(prm[k, 0] - hx))), min(x1, int(np.floor(prm[k, 0] + hx)))


@njit(parallel=True, cache=True, error_model="numpy")
def contribution_capacity(offsets, prm, width, height, tile, ntx):
    """Stream offsets [ntiles+1] for :func:`forward_tiles_store`: each tile gets the sum over its
    entries of their footprint box (:func:`_row_range` x :func:`_col_range`) inside the tile, an
    upper bound on the contributions it can composite (the forward clips its row spans to the same
    box, so the bound holds whatever the rounding)."""
    nt = offsets.shape[0] - 1
    cap = np.zeros(nt + 1, np.int64)
    for t in prange(nt):
        x0, y0, x1, y1 = _tile_box(t, ntx, tile, width, height)
        acc = 0
        for k in range(offsets[t], offsets[t + 1]):
            if prm[k, 8] < 0.0:
                continue
            ya, yb = _row_range(prm, k, y0, y1)
            xa, xb = _col_range(prm, k, x0, x1)
            if yb >= ya and xb >= xa:
                acc += (yb - ya + 1) * (xb - xa + 1)
        cap[t + 1] = acc
    return np.cumsum(cap)


@njit(parallel=True, cache=True, error_model="numpy", fastmath=FAST)
def _forward_core(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min, t_min,
                  out_c, out_d, out_t, out_end, store, cap, cstart, ccount, cpix, cval):
    """Front-to-back compositing (3DGS eq. (3)) per tile; writes colour, depth, T and list end.

    Entries are visited in depth order and each is splatted onto the pixels of its analytic
    footprint inside the tile (per-row x interval), which keeps every pixel's depth order while
    skipping the entries that cannot touch it. Each row first computes the Gaussian values of its
    span in a branch-free loop (vectorised, :func:`exp_neg`), then updates the pixels. ``out_end``
    = index of the entry that terminated the pixel (not composited), or the tile's list end.
    With ``store``, every composited contribution is appended to the tile's stream (from
    ``cap[t]``): its pixel index in the tile (``cpix``) and Gaussian value exp(-sigma) (``cval``);
    entry k's run is ``cstart[k]``, ``ccount[k]`` long, in row-major pixel order.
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
        gbuf = np.empty(tile)
        left = (x1 - x0 + 1) * (y1 - y0 + 1)
        pos = cap[t] if store else 0
        if store:
            for k in range(s, e):
                cstart[k] = pos
                ccount[k] = 0
        for k in range(s, e):
            if left == 0:
                break
            if prm[k, 8] < 0.0:
                continue
            mx, my, ha, b, hc, op, col, dep = (prm[k, 0], prm[k, 1], 0.5 * prm[k, 2], prm[k, 3],
                                               0.5 * prm[k, 4], prm[k, 5], prm[k, 6], prm[k, 7])
            ya, yb = _row_range(prm, k, y0, y1)
            xlo, xhi = _col_range(prm, k, x0, x1)
            p0 = pos
            for py in range(ya, yb + 1):
                xa, xb = _row_span(prm, k, py)
                dy = py - my
                bdy = b * dy
                q = hc * dy * dy
                base = (py - y0) * tile - x0
                pa = max(xlo, xa)
                pb = min(xhi, xb) + 1
                for px in range(pa, pb):          # branch-free: vectorises
                    dx = px - mx
                    sig = dx * (ha * dx + bdy) + q
                    gv = exp_neg(max(sig, 0.0))
                    gbuf[px - pa] = gv if sig >= 0.0 else 0.0
                for px in range(pa, pb):
                    j = base + px
                    gk = gbuf[px - pa]
                    a = min(alpha_max, op * gk)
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
                    if store:
                        cpix[pos] = j
                        cval[pos] = gk
                        pos += 1
            if store:
                cstart[k] = p0
                ccount[k] = pos - p0
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                j = (py - y0) * tile + px - x0
                out_c[py, px] = C[j]
                out_d[py, px] = D[j]
                out_t[py, px] = T[j]
                out_end[py, px] = end[j]


_NO_I64 = np.zeros(1, np.int64)
_NO_I32 = np.zeros(1, np.int32)
_NO_U16 = np.zeros(1, np.uint16)
_NO_F64 = np.zeros(1)


def forward_tiles(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min, t_min,
                  out_c, out_d, out_t, out_end):
    """Forward compositing without a contribution stream (see :func:`_forward_core`)."""
    _forward_core(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min, t_min,
                  out_c, out_d, out_t, out_end, False, _NO_I64, _NO_I64, _NO_I32, _NO_U16, _NO_F64)


def forward_tiles_store(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min,
                        t_min, out_c, out_d, out_t, out_end, cap, cpix, cval):
    """Forward compositing that also records each tile's contributions for
    :func:`backward_stored`; ``cap`` from :func:`contribution_capacity`, ``cpix`` / ``cval``
    ``cap[-1]`` long. Returns (cstart, ccount) per entry."""
    n = prm.shape[0]
    cstart = np.empty(n, np.int64)
    ccount = np.empty(n, np.int32)
    _forward_core(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, alpha_min, t_min,
                  out_c, out_d, out_t, out_end, True, cap, cstart, ccount, cpix, cval)
    return cstart, ccount


@njit(cache=True, inline="always", error_model="numpy")
def _tile_backward_state(x0, y0, x1, y1, tile, t_fin, v_c, v_d, v_a):
    """Per-pixel state a backward kernel starts a tile with (tile-local index): final
    transmittance ``T``, incoming colour/depth/alpha gradients ``VC``, ``VD``, ``VA`` (times
    ``T``), and the colour/depth behind the current entry ``bc``, ``bd`` (zero)."""
    nn = tile * tile
    T = np.ones(nn)
    VC = np.zeros(nn)
    VD = np.zeros(nn)
    VA = np.zeros(nn)
    for py in range(y0, y1 + 1):
        for px in range(x0, x1 + 1):
            j = (py - y0) * tile + px - x0
            T[j] = t_fin[py, px]
            VC[j] = v_c[py, px]
            VD[j] = v_d[py, px]
            VA[j] = v_a[py, px] * t_fin[py, px]
    return T, VC, VD, VA, np.zeros(nn), np.zeros(nn)


@njit(cache=True, inline="always", error_model="numpy", fastmath=FAST)
def _contribution_step(j, gk, dx, dy, ca, cb, cc, op, col, dep, alpha_max, T, VC, VD, VA, bc, bd,
                       g0, g1, g2, g3, g4, g5, g6, g7, g8, g9):
    """One contribution of the back-to-front recursion at tile pixel ``j`` (Gaussian value ``gk``,
    offset ``dx, dy`` from the mean): updates the pixel's transmittance ``T`` and the colour/depth
    behind it (``bc``, ``bd``) in place and returns the entry's ten gradient sums with this
    contribution added (columns as in :func:`backward_tiles`)."""
    raw = op * gk
    a = min(alpha_max, raw)
    inv = 1.0 / (1.0 - a)
    Tk = T[j] * inv                  # transmittance in front of the entry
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
    return g0, g1, g2, g3, g4, g5, g6, g7, g8, g9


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
        T, VC, VD, VA, bc, bd = _tile_backward_state(x0, y0, x1, y1, tile, t_fin, v_c, v_d, v_a)
        EN = np.zeros(tile * tile, np.int64)
        gbuf = np.empty(tile)
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                EN[(py - y0) * tile + px - x0] = ends[py, px]
        for k in range(e - 1, s - 1, -1):
            if prm[k, 8] < 0.0:                      # o < alpha_min: never composited
                for c in range(g.shape[1]):
                    g[k, c] = 0.0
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
                    if min(alpha_max, op * gk) < alpha_min or k >= EN[j]:
                        continue
                    g0, g1, g2, g3, g4, g5, g6, g7, g8, g9 = _contribution_step(
                        j, gk, px - mx, dy, ca, cb, cc, op, col, dep, alpha_max, T, VC, VD, VA, bc, bd,
                        g0, g1, g2, g3, g4, g5, g6, g7, g8, g9)
            g[k, 0], g[k, 1], g[k, 2], g[k, 3], g[k, 4] = g0, g1, g2, g3, g4
            g[k, 5], g[k, 6], g[k, 7], g[k, 8], g[k, 9] = g5, g6, g7, g8, g9


@njit(parallel=True, cache=True, error_model="numpy", fastmath=FAST)
def backward_stored(offsets, prm, width, height, tile, ntx, tile_order, alpha_max, t_fin, v_c, v_d,
                    v_a, cstart, ccount, cpix, cval, g):
    """:func:`backward_tiles` over the contributions the forward recorded
    (:func:`forward_tiles_store`): no footprint geometry, no exp and no skip tests. Same
    per-pixel recursion, same per-entry summation order, same columns of ``g``."""
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        x0, y0, x1, y1 = _tile_box(t, ntx, tile, width, height)
        s = offsets[t]
        e = offsets[t + 1]
        T, VC, VD, VA, bc, bd = _tile_backward_state(x0, y0, x1, y1, tile, t_fin, v_c, v_d, v_a)
        PX = np.zeros(tile * tile)
        PY = np.zeros(tile * tile)
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                j = (py - y0) * tile + px - x0
                PX[j] = px
                PY[j] = py
        for k in range(e - 1, s - 1, -1):
            mx, my, ca, cb, cc, op, col, dep = (prm[k, 0], prm[k, 1], prm[k, 2], prm[k, 3], prm[k, 4],
                                                prm[k, 5], prm[k, 6], prm[k, 7])
            g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = g9 = 0.0
            c0 = cstart[k]
            for c in range(c0, c0 + ccount[k]):
                j = cpix[c]
                g0, g1, g2, g3, g4, g5, g6, g7, g8, g9 = _contribution_step(
                    j, cval[c], PX[j] - mx, PY[j] - my, ca, cb, cc, op, col, dep, alpha_max, T, VC, VD, VA,
                    bc, bd, g0, g1, g2, g3, g4, g5, g6, g7, g8, g9)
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
