"""SE(3) and Sim(3) Lie-group operations in torch (batched over leading dims, float32/float64).

Conventions (as DROID-SLAM / lietorch): a tangent vector of SE(3) is ``xi = [rho (3), omega (3)]``
(translation part first, rotation part second); of Sim(3) ``[rho, omega, sigma]`` with scale
``s = exp(sigma)``. Group elements are 4x4 matrices ``[[s R, t], [0, 1]]``. Updates are *left*
retractions ``T <- exp(xi) T`` (the perturbation lives in the frame the pose maps into, i.e. the
camera frame for ``T_cw``), which is what the Jacobians below are written for.
"""
from __future__ import annotations

import torch

_EPS = 1e-8


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrices ``[w]x`` (..., 3, 3) of vectors (..., 3)."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack([torch.stack([z, -zz, y], -1),
                        torch.stack([zz, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)


def vee(W: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat`."""
    return torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)


def _so3_coeffs(theta: torch.Tensor):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = torch.where(small, torch.ones_like(theta), theta)
    A = torch.where(small, 1 - t2 / 6, torch.sin(ts) / ts)
    B = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(ts)) / (ts * ts))
    C = torch.where(small, 1.0 / 6 - t2 / 120, (ts - torch.sin(ts)) / (ts ** 3))
    return A, B, C


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) (Rodrigues)."""
    theta = w.norm(dim=-1)
    A, B, _ = _so3_coeffs(theta)
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (..., 3) of rotation matrices (..., 3, 3); stable near 0 and pi."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    v = vee(R - R.transpose(-1, -2))  # = 2 sin(theta) axis
    theta = torch.atan2(0.5 * v.norm(dim=-1), (tr - 1) / 2)
    sin = torch.sin(theta)
    small = theta < 1e-4
    scale = torch.where(small, 0.5 + theta * theta / 12,
                        theta / (2 * torch.where(small, torch.ones_like(sin), sin).clamp_min(1e-300)))
    w = v * scale[..., None]
    near_pi = theta > 2.5
    if bool(near_pi.any()):
        # symmetric part: (R + R^T)/2 - I = B (w w^T - theta^2 I), B = (1 - cos theta)/theta^2
        B = (1 - torch.cos(theta)) / (theta * theta).clamp_min(1e-300)
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        M = (0.5 * (R + R.transpose(-1, -2)) - eye) / B[..., None, None] + (theta * theta)[..., None, None] * eye
        d = torch.diagonal(M, dim1=-2, dim2=-1)
        k = d.argmax(dim=-1, keepdim=True)
        col = torch.gather(M, -1, k[..., None, :].expand(M.shape[:-1] + (1,)))[..., 0]
        dk = torch.gather(d, -1, k)[..., 0].clamp_min(1e-300)
        w_pi = col / torch.sqrt(dk)[..., None]
        sgn = torch.sign((w_pi * v).sum(-1))
        sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
        w = torch.where(near_pi[..., None], w_pi * sgn[..., None], w)
    return w


def so3_left_jacobian(w: torch.Tensor) -> torch.Tensor:
    """Left Jacobian J_l(w) = I + B [w]x + C [w]x^2 of SO(3) (..., 3, 3)."""
    theta = w.norm(dim=-1)
    _, B, C = _so3_coeffs(theta)
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + B[..., None, None] * K + C[..., None, None] * (K @ K)


def so3_left_jacobian_inv(w: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian of SO(3) (..., 3, 3)."""
    theta = w.norm(dim=-1)
    small = theta < 1e-4
    ts = torch.where(small, torch.ones_like(theta), theta)
    D = torch.where(small, 1.0 / 12 + theta * theta / 720,
                    (1 - ts * torch.sin(ts) / (2 * (1 - torch.cos(ts)))) / (ts * ts))
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye - 0.5 * K + D[..., None, None] * (K @ K)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """4x4 rigid transforms (..., 4, 4) from tangent vectors ``[rho, omega]`` (..., 6)."""
    rho, w = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    t = (so3_left_jacobian(w) @ rho[..., None])[..., 0]
    T = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Tangent vectors ``[rho, omega]`` (..., 6) of rigid transforms (..., 4, 4)."""
    w = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(w) @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, w], -1)


def se3_inv(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    Rt = R.transpose(-1, -2)
    Ti = torch.zeros_like(T)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    Ti[..., 3, 3] = 1
    return Ti


def se3_adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint Ad_T (..., 6, 6) with ``T exp(xi) T^-1 = exp(Ad_T xi)`` for ``xi = [rho, omega]``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    A = torch.zeros(T.shape[:-2] + (6, 6), dtype=T.dtype, device=T.device)
    A[..., :3, :3] = R
    A[..., :3, 3:] = hat(t) @ R
    A[..., 3:, 3:] = R
    return A


def se3_act(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply transforms (..., 4, 4) to points (..., 3) or homogeneous points (..., 4)."""
    if X.shape[-1] == 3:
        return (T[..., :3, :3] @ X[..., None])[..., 0] + T[..., :3, 3]
    Y = (T @ X[..., None])[..., 0]
    return Y


def se3_act_jacobian(X: torch.Tensor) -> torch.Tensor:
    """d(exp(xi) X)/d xi at xi = 0 for points X (..., 3) -> (..., 3, 6), or homogeneous
    points (..., 4) -> (..., 4, 6) (translation columns scaled by the homogeneous W)."""
    if X.shape[-1] == 3:
        eye = torch.eye(3, dtype=X.dtype, device=X.device).expand(X.shape[:-1] + (3, 3))
        return torch.cat([eye, -hat(X)], -1)
    P = X[..., :3]
    W = X[..., 3]
    eye = torch.eye(3, dtype=X.dtype, device=X.device).expand(X.shape[:-1] + (3, 3))
    top = torch.cat([eye * W[..., None, None], -hat(P)], -1)
    bottom = torch.zeros(X.shape[:-1] + (1, 6), dtype=X.dtype, device=X.device)
    return torch.cat([top, bottom], -2)


def se3_interpolate(T0: torch.Tensor, T1: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Geodesic interpolation ``exp(alpha * log(T1 T0^-1)) T0`` (left, as DROID's filler)."""
    d = se3_log(T1 @ se3_inv(T0))
    return se3_exp(d * alpha[..., None]) @ T0


# ------------------------------------------------------------------------------------------
# Sim(3)
# ------------------------------------------------------------------------------------------
def _sim3_generator(xi: torch.Tensor) -> torch.Tensor:
    G = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    G[..., :3, :3] = hat(xi[..., 3:6]) + xi[..., 6, None, None] * torch.eye(3, dtype=xi.dtype, device=xi.device)
    G[..., :3, 3] = xi[..., :3]
    return G


def sim3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Similarity transforms (..., 4, 4) ``[[s R, t], [0, 1]]`` from ``[rho, omega, sigma]`` (..., 7)."""
    return torch.linalg.matrix_exp(_sim3_generator(xi))


def sim3_log(T: torch.Tensor) -> torch.Tensor:
    """Tangent vectors ``[rho, omega, sigma]`` (..., 7) of similarity transforms (..., 4, 4)."""
    sR = T[..., :3, :3]
    s = torch.linalg.det(sR).clamp_min(1e-30) ** (1.0 / 3.0)
    R = sR / s[..., None, None]
    w = so3_log(R)
    sigma = torch.log(s)
    # W = int_0^1 exp(u (sigma I + [w]x)) du is the top-right block of exp([[A, I], [0, 0]])
    A = hat(w) + sigma[..., None, None] * torch.eye(3, dtype=T.dtype, device=T.device)
    M = torch.zeros(T.shape[:-2] + (6, 6), dtype=T.dtype, device=T.device)
    M[..., :3, :3] = A
    M[..., :3, 3:] = torch.eye(3, dtype=T.dtype, device=T.device)
    Wm = torch.linalg.matrix_exp(M)[..., :3, 3:]
    rho = torch.linalg.solve(Wm, T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, w, sigma[..., None]], -1)


def sim3_inv(T: torch.Tensor) -> torch.Tensor:
    """Inverse of similarity transforms (..., 4, 4)."""
    sR = T[..., :3, :3]
    s2 = (sR[..., :, 0] ** 2).sum(-1)
    inv = sR.transpose(-1, -2) / s2[..., None, None]
    Ti = torch.zeros_like(T)
    Ti[..., :3, :3] = inv
    Ti[..., :3, 3] = -(inv @ T[..., :3, 3:4])[..., 0]
    Ti[..., 3, 3] = 1
    return Ti


def sim3_adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint (..., 7, 7) with ``T exp(xi) T^-1 = exp(Ad_T xi)`` for ``xi = [rho, omega, sigma]``."""
    sR = T[..., :3, :3]
    s = torch.linalg.det(sR).clamp_min(1e-30) ** (1.0 / 3.0)
    R = sR / s[..., None, None]
    t = T[..., :3, 3]
    A = torch.zeros(T.shape[:-2] + (7, 7), dtype=T.dtype, device=T.device)
    A[..., :3, :3] = sR
    A[..., :3, 3:6] = hat(t) @ R
    A[..., :3, 6] = -t
    A[..., 3:6, 3:6] = R
    A[..., 6, 6] = 1
    return A


def sim3_act(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply similarity transforms (..., 4, 4) to points (..., 3)."""
    return (T[..., :3, :3] @ X[..., None])[..., 0] + T[..., :3, 3]


def sim3_act_jacobian(X: torch.Tensor) -> torch.Tensor:
    """d(exp(xi) X)/d xi at 0 for points (..., 3) -> (..., 3, 7)."""
    eye = torch.eye(3, dtype=X.dtype, device=X.device).expand(X.shape[:-1] + (3, 3))
    return torch.cat([eye, -hat(X), X[..., None]], -1)
