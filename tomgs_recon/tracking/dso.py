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

A prior that is only relative, smoothly biased and noisy (what a monocular network gives on
thermal frames) must not pull good multi-view depth away, so the paper's alpha values are the
base of a weight that the prior has to earn:

* the scale/shift fit is robust (:func:`align_scale_shift` with ``fit_iters`` Cauchy-reweighted
  rounds), and its spread (:func:`fit_spread`: robust relative residual on the consistent pixels)
  says how well the prior agrees with the multi-view depth;
* each keyframe's prior weight falls with that spread (:func:`keyframe_weight`); a keyframe whose
  weight is below ``min_keyframe_weight`` is treated like the paper's bad frame (layer off);
* per pixel, consistent pixels whose prior disagrees with their depth by much more than the
  keyframe's spread are down-weighted (:func:`prior_weights`);
* when most fitted keyframes are bad, the layer is off for the rest of the sequence
  (``FactorGraph.dso_update``);
* the DSO step (poses fixed) follows a DBA update instead of replacing every other one, so the
  poses get as many updates as without a prior (``alternate``);
* by default (``depth_only``) the layer runs only once the poses are final: the prior refines the
  keyframe depths and cannot move the trajectory. Coupled to the pose updates, a prior that fits
  as well as the multi-view depth by every test the fit has (small sensors: the 1/8 grid averages
  its noise away) still changed ATE by 0.7-1.3x on short sequences, with no gain on average.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from tomgs_recon.tracking.ba import DISP_MIN, BAOptions, disparity_terms
from tomgs_recon.tracking.projective import iproj, projective_transform


@dataclass
class DSOConfig:
    """DSO parameters (GlORIE-SLAM values, docs/odometry.md §3)."""

    alpha1: float = 0.01
    """prior weight on high-error (inconsistent) pixels (paper alpha1)"""
    alpha2: float = 0.1
    """prior gradient weight on consistent pixels (paper alpha2)"""
    consistent_hessian: float = 1.0
    """Hessian weight of consistent pixels (GlORIE BA_with_scale_shift)"""
    eta: float = 0.03
    """consistency tolerance x mean depth (GlORIE 0.01; Huai thermal 0.03)"""
    visible_num: int = 2
    """neighbours that must agree (GlORIE visible_num)"""
    neighbours: int = 3
    """keyframes on each side checked (GlORIE: 6 in total)"""
    max_depth_ratio: float = 3.0
    """valid only below 3x the median valid depth"""
    mono_thres: float = 0.1
    """bad frame if mean |residual| / mean disparity > this (§ 3.2)"""
    min_valid: float = 0.5
    """bad frame if fewer valid pixels than this fraction (§ 3.2)"""
    min_prior: float = 1e-6
    """prior disparities below this are dropped (§ 3.3)"""
    fit_iters: int = 5
    """Cauchy-reweighted rounds of the scale/shift fit (0 = plain least squares)"""
    fit_ref: float = 0.05
    """keyframe weight 1 / (1 + (fit spread / fit_ref)^2)"""
    min_keyframe_weight: float = 0.1
    """below this the keyframe's prior is off (fit spread > 3 x fit_ref)"""
    pixel_k: float = 3.0
    """consistent pixels: weight 1 / (1 + (residual / (pixel_k x spread))^2)"""
    sequence_bad_fraction: float = 0.5
    """more fitted keyframes bad than this: layer off for the sequence"""
    sequence_min_fits: int = 4
    """... judged once this many keyframes have been fitted"""
    depth_only: bool = True
    """True: the layer refines the keyframe depths once the poses are final (``refine_steps`` DSO steps
    after the backend and the filler) and never enters the pose updates, so the trajectory is the one
    without a prior; False: the DSO step follows DBA updates in the frontend and backend (on 160x128
    sequences that raised ATE up to 1.31x with the simulated prior, project measurement)"""
    refine_steps: int = 8
    """DSO steps over all keyframes when ``depth_only``"""
    alternate: bool = False
    """True: the DSO step replaces every other DBA update (paper); False: it follows the DBA update
    (replacing halves the pose updates and raises ATE: bench/RESULTS.md 'Parameter notes')"""

    @classmethod
    def paper(cls) -> "DSOConfig":
        """The paper's layer alone: plain least-squares fit, alpha weights unmodulated, never off
        for the sequence, alternating with DBA (for comparison)."""
        return cls(fit_iters=0, fit_ref=float("inf"), min_keyframe_weight=0.0, pixel_k=float("inf"),
                   sequence_bad_fraction=1.0, alternate=True, depth_only=False)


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


def _masked_median(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Per-row median of ``x`` (K, N) over the entries where ``m`` > 0 (nan for empty rows)."""
    return torch.where(m > 0, x, torch.full_like(x, float("nan"))).nanmedian(-1).values


def fit_spread(prior: torch.Tensor, disp: torch.Tensor, valid: torch.Tensor, theta: torch.Tensor,
               gamma: torch.Tensor) -> torch.Tensor:
    """Robust spread (K) of the aligned prior around the disparities on the ``valid`` pixels:
    1.4826 x the median of |theta D + gamma - d| / d (a standard deviation for Gaussian errors);
    inf where nothing is valid or the fit failed."""
    K = prior.shape[0]
    D = prior.reshape(K, -1).to(torch.float64)
    d = disp.reshape(K, -1).to(torch.float64)
    m = (valid.reshape(K, -1) & (D > 1e-6)).to(torch.float64)
    th = theta.to(torch.float64)[:, None]
    r = ((th * D + gamma.to(torch.float64)[:, None] - d).abs() / d.clamp_min(DISP_MIN))
    s = 1.4826 * _masked_median(r, m)
    return torch.where(torch.isfinite(s) & torch.isfinite(theta), s, torch.full_like(s, float("inf")))


def keyframe_weight(spread: torch.Tensor, cfg: "DSOConfig") -> torch.Tensor:
    """Prior weight (K) in [0, 1] of each keyframe from its :func:`fit_spread`."""
    return 1.0 / (1.0 + (spread / cfg.fit_ref) ** 2)


def prior_weights(prior: torch.Tensor, disp: torch.Tensor, theta: torch.Tensor, gamma: torch.Tensor,
                  consistent: torch.Tensor, spread: torch.Tensor, kf_weight: torch.Tensor,
                  cfg: "DSOConfig") -> torch.Tensor:
    """Per-pixel factor (K, h, w) on the alpha weights: the keyframe's weight, times, on consistent
    pixels, a Cauchy weight of the prior's relative disagreement with the tracked disparity in
    units of ``pixel_k`` x the keyframe's spread (inconsistent pixels, whose disparity is not
    trusted, keep the keyframe's weight: there the prior is what fills them in)."""
    D = prior.to(torch.float64)
    d = disp.to(torch.float64)
    th = torch.nan_to_num(theta.to(torch.float64), nan=0.0)[:, None, None]
    ga = torch.nan_to_num(gamma.to(torch.float64), nan=0.0)[:, None, None]
    r = (th * D + ga - d).abs() / d.clamp_min(DISP_MIN)
    scale = (cfg.pixel_k * spread.to(torch.float64)).clamp_min(1e-6)[:, None, None]
    pix = torch.where(consistent, 1.0 / (1.0 + (r / scale) ** 2), torch.ones_like(r))
    return kf_weight.to(torch.float64)[:, None, None] * pix


def align_scale_shift(prior: torch.Tensor, disp: torch.Tensor, valid: torch.Tensor,
                      weight: torch.Tensor | None = None, mono_thres: float = 0.1,
                      min_valid: float = 0.5, iters: int = 0):
    """Eq. (4): weighted least squares ``theta * prior + gamma ~ disp`` per frame (K, h, w).

    With ``iters`` > 0 the fit is repeated that many times with Cauchy weights on the relative
    residual (scale 2.385 x its robust spread, 95 % efficiency for Gaussian errors), so that the
    pixels where the prior is wrong do not bias theta and gamma.

    Returns ``theta (K)``, ``gamma (K)``, relative residual (K) and ``bad (K)`` (residual /
    mean disparity > mono_thres, non-finite, theta < 0, or valid fraction < min_valid).
    """
    K = prior.shape[0]
    D = prior.reshape(K, -1).to(torch.float64)
    d = disp.reshape(K, -1).to(torch.float64)
    m0 = valid.reshape(K, -1).to(torch.float64) * (D > 1e-6)
    if weight is not None:
        m0 = m0 * weight.reshape(K, -1).to(torch.float64)
    m = m0
    for _ in range(max(0, iters)):
        th, ga = _solve_affine(D, d, m)
        r = (th[:, None] * D + ga[:, None] - d) / d.clamp_min(DISP_MIN)
        s = (1.4826 * _masked_median(r.abs(), m0)).clamp_min(1e-6)
        ok = torch.isfinite(th) & torch.isfinite(s)
        m = torch.where(ok[:, None], m0 / (1.0 + (r / (2.385 * s[:, None])) ** 2), m0)
        m = torch.nan_to_num(m, nan=0.0)
    theta, gamma = _solve_affine(D, d, m)
    # the paper's bad-frame test on every valid pixel (the robust weights only steer the fit)
    res = (m0 * (theta[:, None] * D + gamma[:, None] - d).abs()).sum(-1) / m0.sum(-1).clamp_min(1e-9)
    rel = res / ((m0 * d).sum(-1) / m0.sum(-1).clamp_min(1e-9)).clamp_min(1e-9)
    frac = valid.reshape(K, -1).double().mean(-1)
    bad = ~torch.isfinite(theta) | (theta < 0) | (rel > mono_thres) | (frac < min_valid)
    return theta, gamma, rel, bad


def _solve_affine(D: torch.Tensor, d: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form weighted least squares (theta, gamma) per row (nan where degenerate)."""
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
    return theta, gamma


def dso_step(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
             weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, prior: torch.Tensor,
             theta: torch.Tensor, gamma: torch.Tensor, consistent: torch.Tensor,
             active: torch.Tensor, cfg: DSOConfig, opts: BAOptions | None = None,
             eta: float | None = None, prior_weight: torch.Tensor | None = None):
    """Eq. (3): one Gauss-Newton step on disparities, theta and gamma with the poses fixed.

    ``prior`` (K, h, w) prior disparity, ``consistent`` (K, h, w) multi-view mask,
    ``active`` (K,) keyframes whose prior is used (good frames), ``prior_weight`` (K, h, w) an
    optional factor on the alpha weights (:func:`prior_weights`); the damping, confidence scale and
    Huber threshold come from ``opts``, the disparity damping ``eta`` from ``opts.disp_damping``
    when None. Returns (disps, theta, gamma).
    """
    opts = opts or BAOptions()
    lm, ep = opts.lm, opts.ep
    eta = opts.disp_damping if eta is None else eta
    K, h, w = disps.shape
    N = h * w
    disps = disps.to(torch.float64)
    C, gz = disparity_terms(poses, disps, intr, target, weight, ii, jj, opts.weight_scale, opts.robust_delta)
    C, gz = C.reshape(K, N), gz.reshape(K, N)
    D = prior.reshape(K, N).to(torch.float64)
    cons = consistent.reshape(K, N)
    use = active[:, None] & (D > cfg.min_prior)
    a_h = torch.where(cons, torch.full_like(D, cfg.consistent_hessian), torch.full_like(D, cfg.alpha1)) * use
    a_g = torch.where(cons, torch.full_like(D, cfg.alpha2), torch.full_like(D, cfg.alpha1)) * use
    if prior_weight is not None:
        pw = prior_weight.reshape(K, N).to(torch.float64)
        a_h, a_g = a_h * pw, a_g * pw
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
