"""Projective operations on the 1/8 tracking grid: inverse projection of inverse-depth maps,
reprojection of keyframe i's pixels into keyframe j through ``T_j T_i^-1`` and its Jacobians.

Points are homogeneous ``X = [(x - cx)/fx, (y - cy)/fy, 1, d]`` (d = disparity), so a transform
acts as ``X_j = T_ji X`` and depth never appears in a division before projection (DROID-SLAM's
parametrisation). Pose Jacobians are for left perturbations ``T <- exp(xi) T`` in frame j's
tangent space; ``J_i = -J_j Ad(T_ji)`` (docs/odometry.md §2.4).
"""
from __future__ import annotations

import torch

from tomgs_recon.geometry.lie import se3_adjoint, se3_inv

MIN_DEPTH = 0.2  # transformed z below this is invalid (DROID python ops; CUDA kernel uses 0.25)


def coords_grid(h: int, w: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """Grid coordinates (h, w, 2) holding (x, y) of every cell."""
    y, x = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                          torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([x, y], -1)


def iproj(disps: torch.Tensor, intr: torch.Tensor) -> torch.Tensor:
    """Homogeneous points (..., h, w, 4) of disparity maps (..., h, w); intr = (fx, fy, cx, cy)."""
    h, w = disps.shape[-2:]
    g = coords_grid(h, w, disps.dtype, disps.device)
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    X = ((g[..., 0] - cx) / fx).expand(disps.shape)
    Y = ((g[..., 1] - cy) / fy).expand(disps.shape)
    return torch.stack([X, Y, torch.ones_like(disps), disps], -1)


def proj(X: torch.Tensor, intr: torch.Tensor, jacobian: bool = False):
    """Pixel coordinates (..., 2) of homogeneous points (..., 4); optionally d(uv)/dX (..., 2, 4)."""
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    Z = X[..., 2]
    Zs = torch.where(Z.abs() < 0.5 * MIN_DEPTH, torch.full_like(Z, MIN_DEPTH), Z)
    u = fx * X[..., 0] / Zs + cx
    v = fy * X[..., 1] / Zs + cy
    uv = torch.stack([u, v], -1)
    if not jacobian:
        return uv
    zero = torch.zeros_like(Z)
    iz = 1.0 / Zs
    J = torch.stack([
        torch.stack([fx * iz, zero, -fx * X[..., 0] * iz * iz, zero], -1),
        torch.stack([zero, fy * iz, -fy * X[..., 1] * iz * iz, zero], -1),
    ], -2)
    return uv, J


def relative_poses(poses: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor) -> torch.Tensor:
    """T_ji = T_j T_i^-1 for edges (E, 4, 4) of world-to-camera poses (K, 4, 4)."""
    return poses[jj] @ se3_inv(poses[ii])


def _reproject_fast(poses, disps, intr, ii, jj):
    """coords, valid of :func:`projective_transform` (float64 CPU) by the fused numba kernel."""
    from tomgs_recon.tracking.kernels import reproject

    K, h, w = disps.shape
    N, E = h * w, ii.numel()
    g = coords_grid(h, w, torch.float64)
    xn = ((g[..., 0] - intr[2]) / intr[0]).reshape(N).contiguous().numpy()
    yn = ((g[..., 1] - intr[3]) / intr[1]).reshape(N).contiguous().numpy()
    Tji = relative_poses(poses, ii, jj).contiguous()
    coords = torch.empty(E, h, w, 2, dtype=torch.float64)
    valid = torch.empty(E, h, w, dtype=torch.bool)
    reproject(Tji.numpy(), disps.reshape(K, N).contiguous().numpy(), ii.numpy().astype("int64"), xn, yn,
              intr.contiguous().numpy(), coords.numpy().reshape(E, N, 2), valid.numpy().reshape(E, N))
    return coords, valid


def projective_transform(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor,
                         ii: torch.Tensor, jj: torch.Tensor, jacobian: bool = False,
                         jacobian_i: bool = True):
    """Reproject keyframe ``ii[e]``'s grid into keyframe ``jj[e]``.

    Returns ``coords (E, h, w, 2)``, ``valid (E, h, w)`` (both depths > MIN_DEPTH) and, with
    ``jacobian``, ``Ji, Jj (E, h, w, 2, 6)`` and ``Jz (E, h, w, 2)`` (d coords / d disparity of i);
    ``Ji`` is None when ``jacobian_i`` is False (callers that derive it from ``J_j``).
    Without Jacobians, float64 CPU inputs go through the fused kernel :func:`.kernels.reproject`.
    """
    if (not jacobian and poses.dtype == torch.float64 and disps.dtype == torch.float64
            and intr.dtype == torch.float64 and poses.device.type == "cpu" and disps.device.type == "cpu"
            and not poses.requires_grad and not disps.requires_grad):
        return _reproject_fast(poses, disps, intr, ii, jj)
    X0 = iproj(disps[ii], intr)                       # E h w 4
    Tji = relative_poses(poses, ii, jj)               # E 4 4
    X1 = torch.einsum("eab,ehwb->ehwa", Tji, X0)
    # depth of the point in j is X1_z / d; z > MIN_DEPTH  <=>  X1_z > MIN_DEPTH * d
    valid = (X1[..., 2] > MIN_DEPTH * X0[..., 3]) & (X0[..., 3] > 0) & (X1[..., 2] > 1e-3)
    if not jacobian:
        return proj(X1, intr), valid
    fx, fy = intr[0], intr[1]
    X, Y, Z, Wh = X1[..., 0], X1[..., 1], X1[..., 2], X1[..., 3]
    Z = torch.where(Z.abs() < 0.5 * MIN_DEPTH, torch.full_like(Z, MIN_DEPTH), Z)
    iz = 1.0 / Z
    x, y = X * iz, Y * iz
    uv = torch.stack([fx * x + intr[2], fy * y + intr[3]], -1)
    zero = torch.zeros_like(Z)
    # d uv / d xi_j for xi = [rho, omega] (left perturbation, homogeneous point), closed form
    Ju = torch.stack([fx * Wh * iz, zero, -fx * x * Wh * iz, -fx * x * y, fx * (1 + x * x), -fx * y], -1)
    Jv = torch.stack([zero, fy * Wh * iz, -fy * y * Wh * iz, -fy * (1 + y * y), fy * x * y, fy * x], -1)
    Jj = torch.stack([Ju, Jv], -2)                    # E h w 2 6
    E_, h_, w_ = Jj.shape[:3]
    Ji = None
    if jacobian_i:
        Ad = se3_adjoint(Tji)                             # E 6 6
        Ji = -torch.bmm(Jj.reshape(E_, -1, 6), Ad).reshape(Jj.shape)
    t = Tji[:, :3, 3]                                 # d X1 / d d = translation of T_ji
    tx, ty, tz = (t[:, k, None, None] for k in range(3))
    Jz = torch.stack([fx * iz * (tx - x * tz), fy * iz * (ty - y * tz)], -1)
    return uv, valid, Ji, Jj, Jz


def induced_flow(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor,
                 jj: torch.Tensor, translation_only: bool = False):
    """Flow (E, h, w, 2) of i's grid into j, optionally with the relative rotation removed."""
    if translation_only:
        Tji = relative_poses(poses, ii, jj).clone()
        Tji[:, :3, :3] = torch.eye(3, dtype=poses.dtype, device=poses.device)
        X0 = iproj(disps[ii], intr)
        X1 = torch.einsum("eab,ehwb->ehwa", Tji, X0)
        uv = proj(X1, intr)
        valid = (X1[..., 2] > MIN_DEPTH * X0[..., 3]) & (X0[..., 3] > 0)
    else:
        uv, valid = projective_transform(poses, disps, intr, ii, jj)
    h, w = disps.shape[-2:]
    return uv - coords_grid(h, w, poses.dtype, poses.device), valid


def frame_distance(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor,
                   jj: torch.Tensor, beta: float = 0.3, min_valid: float = 0.75) -> torch.Tensor:
    """DROID frame distance: mean induced flow in grid pixels, beta * full-pose flow +
    (1 - beta) * translation-only flow, 1000 where < ``min_valid`` of pixels are valid,
    averaged over both directions (docs/odometry.md §2.5)."""

    def one(a, b):
        f1, v1 = induced_flow(poses, disps, intr, a, b)
        f2, v2 = induced_flow(poses, disps, intr, a, b, translation_only=True)
        v = (v1 & v2).to(poses.dtype)
        n = v.sum((1, 2)).clamp_min(1)
        m = beta * (f1.norm(dim=-1) * v).sum((1, 2)) / n + (1 - beta) * (f2.norm(dim=-1) * v).sum((1, 2)) / n
        frac = v.mean((1, 2))
        return torch.where(frac < min_valid, torch.full_like(m, 1000.0), m)

    return 0.5 * (one(ii, jj) + one(jj, ii))


def warp_disparity(pose_i: torch.Tensor, disp_i: torch.Tensor, pose_j: torch.Tensor, intr: torch.Tensor,
                   min_coverage: float = 0.3, fill: str = "nearest") -> torch.Tensor | None:
    """Keyframe i's disparity map (h, w) carried into a camera at ``pose_j`` (world-to-camera):
    every cell of i is moved to the cell its point projects to in j, with the point's disparity
    in j (``d / z_j`` of ``X_j = T_ji X``); where several land in one cell the nearest (largest
    disparity) wins, cells that none reaches take the value of the nearest reached cell
    (``fill="nearest"``) or the median of the reached ones (``fill="median"``). None
    when fewer than ``min_coverage`` of j's cells are reached (too little overlap to carry)."""
    import numpy as np
    from scipy.ndimage import distance_transform_edt

    h, w = disp_i.shape
    X = iproj(disp_i.to(torch.float64)[None], intr.to(torch.float64))[0]          # h w 4
    Tji = (pose_j.to(torch.float64) @ se3_inv(pose_i.to(torch.float64)))
    X1 = X @ Tji.T
    z = X1[..., 2]
    ok = (z > MIN_DEPTH * X[..., 3]) & (X[..., 3] > 0)
    uv = proj(X1, intr.to(torch.float64))
    u, v = uv[..., 0].round(), uv[..., 1].round()
    ok = ok & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    if not bool(ok.any()):
        return None
    idx = (v[ok] * w + u[ok]).long()
    d_j = X[..., 3][ok] / z[ok]
    out = torch.full((h * w,), -1.0, dtype=torch.float64).scatter_reduce(0, idx, d_j, reduce="amax")
    out = out.reshape(h, w).numpy()
    reached = out > 0
    if reached.mean() < min_coverage:
        return None
    if fill == "median":
        out[~reached] = np.median(out[reached])
        return torch.from_numpy(out)
    _, (iy, ix) = distance_transform_edt(~reached, return_indices=True)
    return torch.from_numpy(out[iy, ix].copy())
