"""DSO layer (GlORIE-SLAM, docs/odometry.md §3): fuse a monocular disparity prior into the tracked
disparities with a per-keyframe affine (scale theta_i, shift gamma_i), poses fixed.

* :func:`multiview_consistency` -- § 3.1: a pixel is consistent when its 3-D point agrees with
  at least ``visible_num`` neighbouring keyframes within ``eta * mean depth``.
* :func:`align_scale_shift` -- eq. (4): closed-form weighted least squares of theta, gamma on
  low-error (consistent) pixels, with GlORIE's bad-frame test (§ 3.2).
* :func:`dso_step` -- eq. (3): one damped Gauss-Newton step on disparities + (theta, gamma) with
  the flow reprojection term (poses fixed) plus the prior term ``d - (theta D + gamma)`` weighted
  per § 3.3 (high-error pixels alpha1 = 0.01; consistent pixels Hessian 1.0 / gradient 0.1, i.e.
  alpha2 = 0.1 with extra damping); disparities are Schur-eliminated, leaving one 2x2 system per
  keyframe.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from tomgs_recon.tracking.ba import DISP_MIN, disparity_terms
from tomgs_recon.tracking.projective import iproj, projective_transform


@dataclass
class DSOConfig:
    """DSO parameters (GlORIE-SLAM values, docs/odometry.md §3)."""

    alpha1: float = 0.01        # prior weight on high-error (inconsistent) pixels (paper alpha1)
    alpha2: float = 0.1         # prior gradient weight on consistent pixels (paper alpha2)
    consistent_hessian: float = 1.0  # Hessian weight of consistent pixels (GlORIE BA_with_scale_shift)
    eta: float = 0.03           # consistency tolerance x mean depth (GlORIE 0.01; Huai thermal 0.03)
    visible_num: int = 2        # neighbours that must agree (GlORIE visible_num)
    neighbours: int = 3         # keyframes on each side checked (GlORIE: 6 in total)
    max_depth_ratio: float = 3.0  # valid only below 3x the median valid depth
    mono_thres: float = 0.1     # bad frame if mean |residual| / mean disparity > this (§ 3.2)
    min_valid: float = 0.5      # bad frame if fewer valid pixels than this fraction (§ 3.2)
    min_prior: float = 1e-6     # prior disparities below this are dropped (§ 3.3)


def multiview_consistency(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor,
                          eta: float = 0.03, visible_num: int = 2, neighbours: int = 3,
                          max_depth_ratio: float = 3.0) -> torch.Tensor:
    """Multi-view-consistent mask (K, h, w) of keyframe disparities (poses in time order), § 3.1."""
    K, h, w = disps.shape
    if K < 2:
        return torch.zeros(K, h, w, dtype=torch.bool)
    ii, jj = [], []
    for k in range(K):
        for o in range(-neighbours, neighbours + 1):
            if o != 0 and 0 <= k + o < K:
                ii.append(k)
                jj.append(k + o)
    ii = torch.tensor(ii)
    jj = torch.tensor(jj)
    poses = poses.to(torch.float64)
    disps = disps.to(torch.float64)
    coords, valid = projective_transform(poses, disps, intr.to(torch.float64), ii, jj)
    # projected depth in j
    X0 = iproj(disps[ii], intr.to(torch.float64))
    Tji = poses[jj] @ torch.linalg.inv(poses[ii])
    X1 = torch.einsum("eab,ehwb->ehwa", Tji, X0)
    zproj = X1[..., 2] / X0[..., 3].clamp_min(DISP_MIN)
    depth = 1.0 / disps.clamp_min(DISP_MIN)
    mean_depth = depth.reshape(K, -1).mean(-1)
    tol = (eta * mean_depth)[ii][:, None, None]
    x0 = torch.floor(coords[..., 0]).long()
    y0 = torch.floor(coords[..., 1]).long()
    hit = torch.zeros_like(valid)
    for dx in (0, 1):
        for dy in (0, 1):
            xs, ys = x0 + dx, y0 + dy
            inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
            xs_c, ys_c = xs.clamp(0, w - 1), ys.clamp(0, h - 1)
            zc = depth[jj[:, None, None], ys_c, xs_c]
            hit |= inside & ((zproj - zc).abs() < tol)
    hit &= valid
    hits = torch.zeros(K, h, w, dtype=torch.long).index_add_(0, ii, hit.long())
    ok = hits >= visible_num
    # median depth of the consistent pixels per keyframe (all pixels where none is consistent)
    any_ok = ok.reshape(K, -1).any(-1, keepdim=True)
    sel = torch.where(any_ok, ok.reshape(K, -1), torch.ones_like(any_ok))
    med = torch.where(sel, depth.reshape(K, -1), torch.full_like(depth.reshape(K, -1), float("nan"))).nanmedian(-1).values
    return ok & (depth < max_depth_ratio * med[:, None, None])


def align_scale_shift(prior: torch.Tensor, disp: torch.Tensor, valid: torch.Tensor,
                      weight: torch.Tensor | None = None, mono_thres: float = 0.1,
                      min_valid: float = 0.5):
    """Eq. (4): weighted least squares ``theta * prior + gamma ~ disp`` per frame (K, h, w).

    Returns ``theta (K)``, ``gamma (K)``, relative residual (K) and ``bad (K)`` (residual /
    mean disparity > mono_thres, non-finite, theta < 0, or valid fraction < min_valid).
    """
    K = prior.shape[0]
    D = prior.reshape(K, -1).to(torch.float64)
    d = disp.reshape(K, -1).to(torch.float64)
    m = valid.reshape(K, -1).to(torch.float64) * (D > 1e-6)
    if weight is not None:
        m = m * weight.reshape(K, -1).to(torch.float64)
    a00 = (m * D * D).sum(-1)
    a01 = (m * D).sum(-1)
    a11 = m.sum(-1)
    b0 = (m * D * d).sum(-1)
    b1 = (m * d).sum(-1)
    det = a00 * a11 - a01 * a01
    det_s = torch.where(det.abs() < 1e-12, torch.ones_like(det), det)
    theta = (a11 * b0 - a01 * b1) / det_s
    gamma = (-a01 * b0 + a00 * b1) / det_s
    theta = torch.where(det.abs() < 1e-12, torch.full_like(theta, float("nan")), theta)
    res = (m * (theta[:, None] * D + gamma[:, None] - d).abs()).sum(-1) / a11.clamp_min(1e-9)
    rel = res / ((m * d).sum(-1) / a11.clamp_min(1e-9)).clamp_min(1e-9)
    frac = valid.reshape(K, -1).double().mean(-1)
    bad = ~torch.isfinite(theta) | (theta < 0) | (rel > mono_thres) | (frac < min_valid)
    return theta, gamma, rel, bad


def dso_step(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
             weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, prior: torch.Tensor,
             theta: torch.Tensor, gamma: torch.Tensor, consistent: torch.Tensor,
             active: torch.Tensor, cfg: DSOConfig, lm: float = 1e-4, ep: float = 0.1,
             eta: float = 1e-3, weight_scale: float = 1e-3, robust_delta: float | None = None):
    """Eq. (3): one Gauss-Newton step on disparities, theta and gamma with the poses fixed.

    ``prior`` (K, h, w) prior disparity, ``consistent`` (K, h, w) multi-view mask,
    ``active`` (K,) keyframes whose prior is used (good frames). Returns (disps, theta, gamma).
    """
    K, h, w = disps.shape
    N = h * w
    disps = disps.to(torch.float64)
    C, gz = disparity_terms(poses, disps, intr, target, weight, ii, jj, weight_scale, robust_delta)
    C, gz = C.reshape(K, N), gz.reshape(K, N)
    D = prior.reshape(K, N).to(torch.float64)
    cons = consistent.reshape(K, N)
    use = active[:, None] & (D > cfg.min_prior)
    a_h = torch.where(cons, torch.full_like(D, cfg.consistent_hessian), torch.full_like(D, cfg.alpha1)) * use
    a_g = torch.where(cons, torch.full_like(D, cfg.alpha2), torch.full_like(D, cfg.alpha1)) * use
    d = disps.reshape(K, N)
    th = torch.nan_to_num(theta.to(torch.float64), nan=0.0)
    ga = torch.nan_to_num(gamma.to(torch.float64), nan=0.0)
    e = d - (th[:, None] * D + ga[:, None])
    c = C + a_h + eta
    rhs_d = gz - a_g * e
    # coupling of pixel disparity with (theta, gamma): u = -a_h [D, 1]
    u0, u1 = -a_h * D, -a_h
    M00 = (a_h * D * D).sum(-1) - (u0 * u0 / c).sum(-1)
    M01 = (a_h * D).sum(-1) - (u0 * u1 / c).sum(-1)
    M11 = a_h.sum(-1) - (u1 * u1 / c).sum(-1)
    r0 = (a_g * e * D).sum(-1) - (u0 * rhs_d / c).sum(-1)
    r1 = (a_g * e).sum(-1) - (u1 * rhs_d / c).sum(-1)
    M00 = M00 + ep + lm * M00
    M11 = M11 + ep + lm * M11
    det = M00 * M11 - M01 * M01
    ok = active & (det > 1e-18)
    det = torch.where(ok, det, torch.ones_like(det))
    dth = torch.where(ok, (M11 * r0 - M01 * r1) / det, torch.zeros_like(det))
    dga = torch.where(ok, (-M01 * r0 + M00 * r1) / det, torch.zeros_like(det))
    dd = (rhs_d - u0 * dth[:, None] - u1 * dga[:, None]) / c
    new_d = (d + dd).clamp_min(DISP_MIN).reshape(K, h, w)
    return new_d, th + dth, ga + dga
