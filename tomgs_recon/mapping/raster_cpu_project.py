"""numba EWA projection with a hand-written vector-Jacobian product (the ``cpu`` backend's front end).

Same maths as :func:`.raster.project_gaussians` (torch autograd, used by the reference backend and
checked against it in tests): ``p = R m + t``; ``Sigma = R_q S S^T R_q^T`` (3DGS eq. (6));
``Sigma2 = J R Sigma R^T J^T + eps2d I`` (3DGS eq. (5), J with gsplat's 1.3 x FoV clamp);
``conic = Sigma2^-1``; ``(u, v) = (fx x/z + cx, fy y/z + cy)``; per-axis radius ceil(3.33 sigma);
culling by near/far plane, det <= 0 and image bounds. Float64 throughout.
"""
from __future__ import annotations

import numpy as np
import torch

from . import raster_cpu_kernels as _kern  # noqa: F401  (sets the numba cache dir first)
from numba import njit, prange

from .raster import Projection, RasterConfig


@njit(cache=True, inline="always", error_model="numpy")
def _quat_rot(q, R):
    """Write R(q / |q|) into R [3,3]; return (w, x, y, z, |q|) of the normalised quaternion."""
    n = max(np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12)
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return w, x, y, z, n


@njit(cache=True, inline="always", error_model="numpy")
def _jacobian(x, y, z, fx, fy, lims):
    """gsplat's clamped perspective Jacobian entries (J00, J02, J11, J12) and clamp flags."""
    rx, ry = x / z, y / z
    clx = rx < -lims[1] or rx > lims[0]
    cly = ry < -lims[3] or ry > lims[2]
    tx = z * min(max(rx, -lims[1]), lims[0])
    ty = z * min(max(ry, -lims[3]), lims[2])
    return fx / z, -fx * tx / (z * z), fy / z, -fy * ty / (z * z), clx, cly, tx, ty


@njit(parallel=True, cache=True, error_model="numpy")
def project_forward(means, quats, scales, Rc, tc, fx, fy, cx, cy, width, height, eps2d, near, far,
                    radius_sigmas, lims, out, Rq, Wm):
    """Columns of ``out`` [N, 11]: u, v, conic a, b, c, z, cov a, b, c, radius x, radius y (0 = culled).

    Sigma_c = V V^T with V = Rc R_q diag(s) (eq. (6) seen from the camera); the 2-D covariance is
    P P^T with P = J V (eq. (5)). ``Rq`` and ``Wm = Rc R_q`` [N,3,3] are kept for the backward.
    """
    for g in prange(means.shape[0]):
        x = Rc[0, 0] * means[g, 0] + Rc[0, 1] * means[g, 1] + Rc[0, 2] * means[g, 2] + tc[0]
        y = Rc[1, 0] * means[g, 0] + Rc[1, 1] * means[g, 1] + Rc[1, 2] * means[g, 2] + tc[1]
        z = Rc[2, 0] * means[g, 0] + Rc[2, 1] * means[g, 1] + Rc[2, 2] * means[g, 2] + tc[2]
        out[g, 5] = z
        if not (z > near and z < far):
            for j in (2, 3, 4, 6, 7, 8, 9, 10):
                out[g, j] = 0.0
            out[g, 0], out[g, 1] = cx, cy
            continue
        _quat_rot(quats[g], Rq[g])
        for i in range(3):
            for j in range(3):
                Wm[g, i, j] = Rc[i, 0] * Rq[g, 0, j] + Rc[i, 1] * Rq[g, 1, j] + Rc[i, 2] * Rq[g, 2, j]
        j00, j02, j11, j12, _, _, _, _ = _jacobian(x, y, z, fx, fy, lims)
        a = eps2d
        b = 0.0
        c = eps2d
        for k in range(3):
            sk = scales[g, k]
            p0 = (j00 * Wm[g, 0, k] + j02 * Wm[g, 2, k]) * sk
            p1 = (j11 * Wm[g, 1, k] + j12 * Wm[g, 2, k]) * sk
            a += p0 * p0
            b += p0 * p1
            c += p1 * p1
        det = a * c - b * b
        u = fx * x / z + cx
        v = fy * y / z + cy
        rx = np.ceil(radius_sigmas * np.sqrt(max(a, 0.0)))
        ry = np.ceil(radius_sigmas * np.sqrt(max(c, 0.0)))
        ok = (det > 0.0) and (u + rx > -0.5) and (u - rx < width - 0.5) and (v + ry > -0.5) \
            and (v - ry < height - 0.5) and np.isfinite(u) and np.isfinite(v)
        dets = det if det > 0.0 else 1.0
        out[g, 0], out[g, 1] = u, v
        out[g, 2], out[g, 3], out[g, 4] = c / dets, -b / dets, a / dets
        out[g, 6], out[g, 7], out[g, 8] = a, b, c
        out[g, 9] = rx if ok else 0.0
        out[g, 10] = ry if ok else 0.0


@njit(parallel=True, cache=True, error_model="numpy")
def project_backward(means, quats, scales, Rc, tc, fx, fy, lims, fwd, Rq, Wm, v_uv, v_con, v_z,
                     g_means, g_quats, g_scales):
    """Vector-Jacobian product of :func:`project_forward` (culled Gaussians get zero gradient)."""
    for g in prange(means.shape[0]):
        for j in range(3):
            g_means[g, j] = 0.0
            g_scales[g, j] = 0.0
        for j in range(4):
            g_quats[g, j] = 0.0
        if fwd[g, 9] == 0.0:
            continue
        x = Rc[0, 0] * means[g, 0] + Rc[0, 1] * means[g, 1] + Rc[0, 2] * means[g, 2] + tc[0]
        y = Rc[1, 0] * means[g, 0] + Rc[1, 1] * means[g, 1] + Rc[1, 2] * means[g, 2] + tc[1]
        z = fwd[g, 5]
        q = quats[g]
        n = max(np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12)
        w, qx, qy, qz = q[0] / n, q[1] / n, q[2] / n, q[3] / n
        j00, j02, j11, j12, clx, cly, tx, ty = _jacobian(x, y, z, fx, fy, lims)
        a, b, c = fwd[g, 6], fwd[g, 7], fwd[g, 8]
        i1 = 1.0 / (a * c - b * b)
        i2 = i1 * i1
        vA, vB, vC = v_con[g, 0], v_con[g, 1], v_con[g, 2]
        # conic (A, B, C) = (c, -b, a) / det  ->  cov2 (a, b, c)
        va = vA * (-c * c * i2) + vB * (b * c * i2) + vC * (i1 - a * c * i2)
        vb = vA * (2 * b * c * i2) + vB * (-i1 - 2 * b * b * i2) + vC * (2 * a * b * i2)
        vc = vA * (i1 - a * c * i2) + vB * (a * b * i2) + vC * (-a * a * i2)
        # cov2 = P P^T, P = J V, V = W diag(s): dP0 = 2 va P0 + vb P1, dP1 = 2 vc P1 + vb P0
        dj00 = 0.0
        dj02 = 0.0
        dj11 = 0.0
        dj12 = 0.0
        dRq00 = dRq01 = dRq02 = dRq10 = dRq11 = dRq12 = dRq20 = dRq21 = dRq22 = 0.0
        for k in range(3):
            sk = scales[g, k]
            v0, v1, v2 = Wm[g, 0, k] * sk, Wm[g, 1, k] * sk, Wm[g, 2, k] * sk
            p0 = j00 * v0 + j02 * v2
            p1 = j11 * v1 + j12 * v2
            dp0 = 2 * va * p0 + vb * p1
            dp1 = 2 * vc * p1 + vb * p0
            dj00 += dp0 * v0
            dj02 += dp0 * v2
            dj11 += dp1 * v1
            dj12 += dp1 * v2
            dv0 = j00 * dp0
            dv1 = j11 * dp1
            dv2 = j02 * dp0 + j12 * dp1
            g_scales[g, k] = dv0 * Wm[g, 0, k] + dv1 * Wm[g, 1, k] + dv2 * Wm[g, 2, k]
            dw0, dw1, dw2 = dv0 * sk, dv1 * sk, dv2 * sk          # dW[:, k]
            # dRq[:, k] = Rc^T dW[:, k]
            d0 = Rc[0, 0] * dw0 + Rc[1, 0] * dw1 + Rc[2, 0] * dw2
            d1 = Rc[0, 1] * dw0 + Rc[1, 1] * dw1 + Rc[2, 1] * dw2
            d2 = Rc[0, 2] * dw0 + Rc[1, 2] * dw1 + Rc[2, 2] * dw2
            if k == 0:
                dRq00, dRq10, dRq20 = d0, d1, d2
            elif k == 1:
                dRq01, dRq11, dRq21 = d0, d1, d2
            else:
                dRq02, dRq12, dRq22 = d0, d1, d2
        # J(x, y, z), (u, v)(x, y, z) and the depth output z
        z2 = z * z
        z3 = z2 * z
        gx = v_uv[g, 0] * fx / z
        gy = v_uv[g, 1] * fy / z
        gz = -v_uv[g, 0] * fx * x / z2 - v_uv[g, 1] * fy * y / z2 + v_z[g]
        gz += -dj00 * fx / z2 - dj11 * fy / z2
        if clx:                            # J02 = -fx (tx/z) / z with tx/z clamped constant
            gz += dj02 * fx * (tx / z) / z2
        else:                              # J02 = -fx x / z^2
            gx += -dj02 * fx / z2
            gz += dj02 * 2 * fx * x / z3
        if cly:
            gz += dj12 * fy * (ty / z) / z2
        else:
            gy += -dj12 * fy / z2
            gz += dj12 * 2 * fy * y / z3
        for j in range(3):
            g_means[g, j] = Rc[0, j] * gx + Rc[1, j] * gy + Rc[2, j] * gz
        # R(q) -> normalised quaternion -> raw quaternion
        gw = 2 * (-qz * dRq01 + qy * dRq02 + qz * dRq10 - qx * dRq12 - qy * dRq20 + qx * dRq21)
        gqx = 2 * (qy * dRq01 + qz * dRq02 + qy * dRq10 - 2 * qx * dRq11 - w * dRq12
                   + qz * dRq20 + w * dRq21 - 2 * qx * dRq22)
        gqy = 2 * (-2 * qy * dRq00 + qx * dRq01 + w * dRq02 + qx * dRq10 + qz * dRq12
                   - w * dRq20 + qz * dRq21 - 2 * qy * dRq22)
        gqz = 2 * (-2 * qz * dRq00 - w * dRq01 + qx * dRq02 + w * dRq10 - 2 * qz * dRq11
                   + qy * dRq12 + qx * dRq20 + qy * dRq21)
        dot = w * gw + qx * gqx + qy * gqy + qz * gqz
        g_quats[g, 0] = (gw - w * dot) / n
        g_quats[g, 1] = (gqx - qx * dot) / n
        g_quats[g, 2] = (gqy - qy * dot) / n
        g_quats[g, 3] = (gqz - qz * dot) / n


def _fov_limits(K: np.ndarray, width: int, height: int, fov_clamp: float) -> np.ndarray:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    ext = fov_clamp - 1.0
    tx, ty = 0.5 * width / fx, 0.5 * height / fy
    return np.array([(width - cx) / fx + ext * tx, cx / fx + ext * tx,
                     (height - cy) / fy + ext * ty, cy / fy + ext * ty])


def to_np64(t: torch.Tensor) -> np.ndarray:
    """Float64 C-contiguous numpy array of ``t`` (no copy when it already is one). numpy's cast
    costs a fraction of ``Tensor.to`` at these sizes (no intra-op thread dispatch)."""
    if t.dtype not in _NP_DTYPES:
        t = t.to(torch.float64)
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)


_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


def to_torch(a: np.ndarray, dtype: torch.dtype, device) -> torch.Tensor:
    """Contiguous tensor of ``dtype`` on ``device`` from a numpy array (cast by numpy)."""
    nd = _NP_DTYPES.get(dtype)
    if nd is None:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)
    return torch.from_numpy(np.ascontiguousarray(a, dtype=nd)).to(device)


class ProjectCPU(torch.autograd.Function):
    """(means, quats, scales) -> (means2d [N,2], conics [N,3], depths [N]); radii/cov2d as side data."""

    @staticmethod
    def forward(ctx, means, quats, scales, T_cw, K, width, height, cfg: RasterConfig, side: dict):
        Tn, Kn = to_np64(T_cw), to_np64(K)
        Rc, tc = np.ascontiguousarray(Tn[:3, :3]), np.ascontiguousarray(Tn[:3, 3])
        lims = _fov_limits(Kn, width, height, cfg.fov_clamp)
        m, q, s = to_np64(means), to_np64(quats), to_np64(scales)
        out = np.empty((m.shape[0], 11))
        Rq = np.empty((m.shape[0], 3, 3))
        Wm = np.empty((m.shape[0], 3, 3))
        project_forward(m, q, s, Rc, tc, Kn[0, 0], Kn[1, 1], Kn[0, 2], Kn[1, 2], width, height,
                        cfg.eps2d, cfg.near_plane, cfg.far_plane, cfg.radius_sigmas, lims, out, Rq, Wm)
        ctx.np_saved = (m, q, s, Rc, tc, Kn[0, 0], Kn[1, 1], lims, out, Rq, Wm)
        dt, dev = means.dtype, means.device
        side["radius_xy"] = torch.from_numpy(out[:, 9:11].astype(np.int64)).to(dev)
        side["cov2d"] = to_torch(out[:, 6:9], dt, dev)
        return (to_torch(out[:, 0:2], dt, dev), to_torch(out[:, 2:5], dt, dev),
                to_torch(out[:, 5], dt, dev))

    @staticmethod
    def backward(ctx, v_uv, v_con, v_z):
        m, q, s, Rc, tc, fx, fy, lims, out, Rq, Wm = ctx.np_saved
        n = m.shape[0]
        z2 = lambda v, d: np.zeros((n, d)) if v is None else to_np64(v).reshape(n, d)  # noqa: E731
        gm, gq, gs = np.empty((n, 3)), np.empty((n, 4)), np.empty((n, 3))
        project_backward(m, q, s, Rc, tc, fx, fy, lims, out, Rq, Wm, z2(v_uv, 2), z2(v_con, 3),
                         z2(v_z, 1)[:, 0], gm, gq, gs)
        ref = next(v for v in (v_uv, v_con, v_z) if v is not None)
        conv = lambda a: to_torch(a, ref.dtype, ref.device)  # noqa: E731
        return conv(gm), conv(gq), conv(gs), None, None, None, None, None, None


def project_gaussians_cpu(means, quats, scales, T_cw, K, width, height, cfg: RasterConfig) -> Projection:
    """numba version of :func:`.raster.project_gaussians` (same outputs, hand-written gradients)."""
    side: dict = {}
    means2d, conics, depths = ProjectCPU.apply(means, quats, scales, T_cw, K, width, height, cfg, side)
    rxy = side["radius_xy"]
    return Projection(means2d=means2d, conics=conics, depths=depths, cov2d=side["cov2d"],
                      radius_xy=rxy, valid=rxy[:, 0] > 0)
