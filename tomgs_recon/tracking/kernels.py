"""numba kernels of the tracker: the per-pixel work of the dense bundle adjustment (eq. (2), :mod:`.ba`)
and the 8x8 block pooling of the flow operator.

One fused pass over every edge and grid pixel computes the reprojection through ``T_ji``, the
residual, the (Huber-)weighted confidence and the closed-form Jacobians of
:func:`.projective.projective_transform` (J_j for a left perturbation of pose j, J_z for the
disparity of i), and accumulates straight into the quantities the Schur complement needs:
per-edge ``J_j^T W J_j`` (6x6) and ``J_j^T W r``, per-edge-pixel ``J_z^T W J_z``,
``J_z^T W r`` and ``J_j^T W J_z`` (6), and the weighted residual sums of the RMS. The torch
version built ~10 temporaries of (E, h, w, 2, 6) per pass; this does one read of the inputs.

Semantics follow :func:`.projective.projective_transform` and :func:`.ba.robust_weights`
exactly (same validity test, depth clamp, Jacobian formulas); only the order of floating-point
sums differs (results agree to ~1e-15 relative). Serial kernels (no threads): the tracker keeps
the CPU for OpenCV's flow, and numba's and torch's thread pools fight on small machines.

Kernels are compiled with ``cache=True`` (first call in a fresh cache: a few seconds of JIT), in
the folder :mod:`tomgs_recon.numba_cache` chooses.
"""
from __future__ import annotations

import numpy as np

from tomgs_recon.numba_cache import configure

configure(__file__)  # before the first @njit below
from numba import njit  # noqa: E402

MIN_DEPTH = 0.2   # as projective.MIN_DEPTH


@njit(cache=True, fastmath={"reassoc", "contract"})
def edge_terms(T, disps, ii, order, xn, yn, target, weight, intr, weight_scale, delta, jac,
               Hjj, gj, Cz, gzz, Bj):
    """Per-edge BA terms; fills the output arrays (jac) and returns (sum w r^2, sum w, #w>0).

    T (E, 4, 4) = T_ji, disps (K, N), ii (E,) source positions, xn/yn (N,) normalised grid
    coordinates, target/weight (E, N, 2) read at row ``order[e]`` for edge e (no reordered
    copies), intr (fx, fy, cx, cy), delta <= 0: no Huber weights.
    Outputs (only written when ``jac``): Hjj (E, 6, 6), gj (E, 6), Cz/gzz (E, N), Bj (E, N, 6).
    """
    E = T.shape[0]
    N = xn.shape[0]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    wrr = 0.0
    wsum = 0.0
    npos = 0
    Ju = np.empty(6)
    Jv = np.empty(6)
    for e in range(E):
        src = ii[e]
        o = order[e]
        r00, r01, r02, t0 = T[e, 0, 0], T[e, 0, 1], T[e, 0, 2], T[e, 0, 3]
        r10, r11, r12, t1 = T[e, 1, 0], T[e, 1, 1], T[e, 1, 2], T[e, 1, 3]
        r20, r21, r22, t2 = T[e, 2, 0], T[e, 2, 1], T[e, 2, 2], T[e, 2, 3]
        r30, r31, r32, t3 = T[e, 3, 0], T[e, 3, 1], T[e, 3, 2], T[e, 3, 3]
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for n in range(N):
            X0, Y0, d = xn[n], yn[n], disps[src, n]
            X = r00 * X0 + r01 * Y0 + r02 + t0 * d
            Y = r10 * X0 + r11 * Y0 + r12 + t1 * d
            Z = r20 * X0 + r21 * Y0 + r22 + t2 * d
            Wh = r30 * X0 + r31 * Y0 + r32 + t3 * d
            valid = (Z > MIN_DEPTH * d) and (d > 0) and (Z > 1e-3)
            if jac:
                Cz[e, n] = 0.0
                gzz[e, n] = 0.0
                for a in range(6):
                    Bj[e, n, a] = 0.0
            if not valid:
                continue
            Zc = MIN_DEPTH if abs(Z) < 0.5 * MIN_DEPTH else Z
            iz = 1.0 / Zc
            x = X * iz
            y = Y * iz
            rx = target[o, n, 0] - (fx * x + cx)
            ry = target[o, n, 1] - (fy * y + cy)
            wx = weight[o, n, 0] * weight_scale
            wy = weight[o, n, 1] * weight_scale
            if delta > 0:
                nr = max(np.sqrt(rx * rx + ry * ry), 1e-9)
                hub = min(delta / nr, 1.0)
                wx *= hub
                wy *= hub
            wrr += wx * rx * rx + wy * ry * ry
            wsum += wx + wy
            if wx > 0:
                npos += 1
            if wy > 0:
                npos += 1
            if not jac or (wx == 0.0 and wy == 0.0):
                continue
            wiz = Wh * iz
            Ju[0] = fx * wiz
            Ju[1] = 0.0
            Ju[2] = -fx * x * wiz
            Ju[3] = -fx * x * y
            Ju[4] = fx * (1 + x * x)
            Ju[5] = -fx * y
            Jv[0] = 0.0
            Jv[1] = fy * wiz
            Jv[2] = -fy * y * wiz
            Jv[3] = -fy * (1 + y * y)
            Jv[4] = fy * x * y
            Jv[5] = fy * x
            jzx = fx * iz * (t0 - x * t2)
            jzy = fy * iz * (t1 - y * t2)
            Cz[e, n] = wx * jzx * jzx + wy * jzy * jzy
            gzz[e, n] = wx * jzx * rx + wy * jzy * ry
            bx = wx * jzx
            by = wy * jzy
            for a in range(6):
                ua = wx * Ju[a]
                va = wy * Jv[a]
                Bj[e, n, a] = Ju[a] * bx + Jv[a] * by
                g[a] += ua * rx + va * ry
                for b in range(a, 6):
                    H[a, b] += ua * Ju[b] + va * Jv[b]
        if jac:
            for a in range(6):
                gj[e, a] = g[a]
                for b in range(a, 6):
                    Hjj[e, a, b] = H[a, b]
                    Hjj[e, b, a] = H[a, b]
    return wrr, wsum, npos


@njit(cache=True, fastmath={"reassoc", "contract"})
def schur_reduce(Bj, Ad, ii, jj, t0, P, invC, q, slot, Hb, g4, Bs):
    """Subtract E C^-1 E^T from the pose blocks Hb and E C^-1 g_z from g4 (P, 6), in place.

    Block (p, q) of the reduced system is ``Hb[slot[p, q]]`` (6, 6): ``slot`` (P, P) is
    ``arange(P * P)`` for a dense (P * P, 6, 6) array, or the index into a compact list of the
    blocks that can be non-zero (every pair of free poses sharing a source frame).

    Edges are sorted by source ``ii``. Per source frame f the pose terms are the sum over its
    edges of ``B_i = -B_j Ad(T_ji)`` (when f's pose is free; stored in Bs[f] for the back
    substitution) and each edge's ``B_j`` (when j's pose is free); the products of every pair
    of terms weighted by ``1 / C[f]`` are accumulated (upper triangle, mirrored).
    """
    E, N = Bj.shape[0], Bj.shape[1]
    e0 = 0
    while e0 < E:
        f = ii[e0]
        e1 = e0
        while e1 < E and ii[e1] == f:
            e1 += 1
        pf = f - t0
        has_i = 0 <= pf < P
        T = 1 if has_i else 0
        for e in range(e0, e1):
            if 0 <= jj[e] - t0 < P:
                T += 1
        if T == 0:
            e0 = e1
            continue
        A = 6 * T
        G = np.zeros((A, N))                 # term rows, pixels contiguous
        pos = np.empty(T, np.int64)
        k = 0
        if has_i:
            for e in range(e0, e1):
                for n in range(N):
                    for b in range(6):
                        s = 0.0
                        for a in range(6):
                            s += Bj[e, n, a] * Ad[e, a, b]
                        G[b, n] -= s
            for n in range(N):
                for b in range(6):
                    Bs[f, n, b] = G[b, n]
            pos[0] = pf
            k = 1
        for e in range(e0, e1):
            p = jj[e] - t0
            if 0 <= p < P:
                for n in range(N):
                    for b in range(6):
                        G[6 * k + b, n] = Bj[e, n, b]
                pos[k] = p
                k += 1
        Gs = np.empty((A, N))
        for a in range(A):
            for n in range(N):
                Gs[a, n] = G[a, n] * invC[f, n]
        for a in range(A):
            ta, ra = a // 6, a % 6
            s = 0.0
            for n in range(N):
                s += G[a, n] * q[f, n]
            g4[pos[ta], ra] -= s
            for b in range(a, A):
                s = 0.0
                for n in range(N):
                    s += Gs[a, n] * G[b, n]
                tb, rb = b // 6, b % 6
                Hb[slot[pos[ta], pos[tb]], ra, rb] -= s
                if b != a:
                    Hb[slot[pos[tb], pos[ta]], rb, ra] -= s
        e0 = e1


@njit(cache=True)
def schur_back(Bj, Bs, ii, jj, t0, P, dx, back):
    """back[f] += E^T dx: the pose part of the disparity back substitution (in place)."""
    E, N = Bj.shape[0], Bj.shape[1]
    for e in range(E):
        f = ii[e]
        p = jj[e] - t0
        if 0 <= p < P:
            for n in range(N):
                s = 0.0
                for a in range(6):
                    s += Bj[e, n, a] * dx[p, a]
                back[f, n] += s
    for f in range(Bs.shape[0]):
        p = f - t0
        if 0 <= p < P:
            for n in range(N):
                s = 0.0
                for a in range(6):
                    s += Bs[f, n, a] * dx[p, a]
                back[f, n] += s


@njit(cache=True)
def pool_flow(flow, conf, h, w):
    """8x8 block sums of ``conf`` (h, w) and ``flow * conf`` (h, w, 2), float32.

    Bit-identical to numpy's ``x.reshape(h, 8, w, 8, ...).sum(axis=(1, 3))`` (the summation
    order numpy uses: for the 2-D map a pairwise sum of each 8-pixel row then rows in order; for
    the 2-channel map a running sum over rows then columns), 5x faster."""
    wsum = np.zeros((h, w), np.float32)
    fsum = np.zeros((h, w, 2), np.float32)
    for by in range(h):
        for bx in range(w):
            acc = np.float32(0.0)
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            for r in range(8):
                y = 8 * by + r
                x0 = 8 * bx
                c = conf[y, x0:x0 + 8]
                s = ((c[0] + c[1]) + (c[2] + c[3])) + ((c[4] + c[5]) + (c[6] + c[7]))
                acc = s if r == 0 else acc + s
                for k in range(8):
                    a0 += flow[y, x0 + k, 0] * c[k]
                    a1 += flow[y, x0 + k, 1] * c[k]
            wsum[by, bx] = acc
            fsum[by, bx, 0] = a0
            fsum[by, bx, 1] = a1
    return wsum, fsum


@njit(cache=True)
def reproject(T, disps, ii, xn, yn, intr, coords, valid):
    """Grid coordinates (E, N, 2) of source ``ii[e]``'s pixels through T_ji (E, 4, 4) and their
    validity (both depths > MIN_DEPTH), as :func:`.projective.projective_transform` without
    Jacobians; fills ``coords`` and ``valid`` in place."""
    E = T.shape[0]
    N = xn.shape[0]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    for e in range(E):
        src = ii[e]
        r00, r01, r02, t0 = T[e, 0, 0], T[e, 0, 1], T[e, 0, 2], T[e, 0, 3]
        r10, r11, r12, t1 = T[e, 1, 0], T[e, 1, 1], T[e, 1, 2], T[e, 1, 3]
        r20, r21, r22, t2 = T[e, 2, 0], T[e, 2, 1], T[e, 2, 2], T[e, 2, 3]
        for n in range(N):
            X0, Y0, d = xn[n], yn[n], disps[src, n]
            X = r00 * X0 + r01 * Y0 + r02 + t0 * d
            Y = r10 * X0 + r11 * Y0 + r12 + t1 * d
            Z = r20 * X0 + r21 * Y0 + r22 + t2 * d
            valid[e, n] = (Z > MIN_DEPTH * d) and (d > 0) and (Z > 1e-3)
            Zc = MIN_DEPTH if abs(Z) < 0.5 * MIN_DEPTH else Z
            coords[e, n, 0] = fx * X / Zc + cx
            coords[e, n, 1] = fy * Y / Zc + cy
