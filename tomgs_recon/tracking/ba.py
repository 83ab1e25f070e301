"""Dense bundle adjustment over keyframe poses and 1/8-grid disparities, eq. (2) of the paper:

    E(G, d) = sum_(i,j) || p*_ij - Pi(G_ij o Pi^-1(p_i, d_i)) ||^2_{Sigma_ij},  Sigma_ij = diag(w_ij)

solved by damped Gauss-Newton (DROID-SLAM's ``ba`` kernel, docs/odometry.md §2.4): 6x6 pose blocks per
edge, a diagonal disparity block per pixel, the Schur complement ``S = H - E C^-1 E^T`` solved
in float64 (dense Cholesky; for large graphs assembled from its non-zero 6x6 blocks only, see
:func:`block_pattern`, and solved by scipy's sparse LU), pose damping
``diag += ep + lm * diag``, disparity damping ``C += eta``, left retraction ``G <- exp(dx) G``.
Only poses with index in ``[t0, t1)`` move; every source frame's disparity is updated.
The per-pixel work (reprojection, Jacobians, normal-equation terms) and the Schur reduction run in
the numba kernels of :mod:`.kernels`; the pose blocks and the reduced solve stay in torch float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_adjoint, se3_exp, se3_inv, se3_log
from tomgs_recon.tracking.projective import coords_grid, relative_poses

DISP_MIN = 1e-3  # DROID clamps disparities at 0.001


@dataclass
class BAOptions:
    """Solver settings of one update (DROID frontend defaults, docs/odometry.md §2.4)."""

    ba_iters: int = 2
    """Gauss-Newton iterations per update (DROID itrs=2)"""
    lm: float = 1e-4
    """multiplicative pose damping (frontend 1e-4, backend 1e-5)"""
    ep: float = 0.1
    """additive pose damping (frontend 0.1, backend 1e-2)"""
    disp_damping: float = 1e-3
    """disparity damping eta when the operator gives none (DROID 0.2*eta+1e-7)"""
    weight_scale: float = 1e-3
    """confidence -> BA weight (DROID x0.001)"""
    robust_delta: float | None = 1.0
    """Huber threshold in grid px on the reprojection residual"""
    sparse_threshold: int = 150
    """above this many free poses the reduced system is assembled from its non-zero blocks and solved sparse"""
    outlier_dof: float = 5.0
    """before each graph update, cells are down-weighted by a Student-t weight of their rigid reprojection
    residual with this many degrees of freedom and a per-edge scale (student_t_weights; DVO's 5); 0 = off
    (Huber alone). Read by FactorGraph.update only"""
    outlier_min_scale: float = 0.1
    """grid px: floor of that per-edge residual scale"""


@dataclass
class BAInfo:
    """Diagnostics of one BA call (residuals in grid pixels, confidence-weighted RMS)."""

    rms_before: float
    rms_after: float
    valid_fraction: float
    solved: bool


def robust_weights(r: torch.Tensor, delta: float | None) -> torch.Tensor:
    """Huber IRLS weights min(1, delta / |r|) per pixel (|r| over x and y); ones if delta is None."""
    if not delta:
        return torch.ones_like(r[..., 0])
    n = r.norm(dim=-1).clamp_min(1e-9)
    return torch.clamp(delta / n, max=1.0)


def student_t_weights(r: torch.Tensor, w: torch.Tensor, dof: float, min_scale: float,
                      iters: int = 3) -> torch.Tensor:
    """Per-cell weights in (0, 1] of residuals ``r`` (E, h, w, 2) with confidences ``w`` (E, h, w):
    ``dof / (dof + |r|^2 / s_e^2)``, the Student-t IRLS weight relative to a zero residual, with the
    per-edge scale ``s_e^2`` the fixed point of the confidence- and t-weighted mean of ``|r|^2``
    (Kerl et al. 2013, dense visual odometry), floored at ``min_scale``. Unlike Huber's bounded but
    constant pull, a cell whose residual stays far beyond its edge's spread (an object moving on
    its own) stops pulling the poses."""
    r2 = (r * r).sum(-1)
    wsum = w.sum((1, 2)).clamp_min(1e-12)
    s2 = ((w * r2).sum((1, 2)) / wsum).clamp_min(min_scale ** 2)
    for _ in range(iters):
        t = (dof + 2.0) / (dof + r2 / s2[:, None, None])
        s2 = ((w * t * r2).sum((1, 2)) / wsum).clamp_min(min_scale ** 2)
    return dof / (dof + r2 / s2[:, None, None])


def block_pattern(ii: np.ndarray, jj: np.ndarray, t0: int, P: int) -> tuple[np.ndarray, np.ndarray]:
    """Pose blocks of the reduced system that can be non-zero: every ordered pair of free poses
    (index - t0 in [0, P)) that share a source frame (the source and the targets of its edges, as
    the Schur complement over the source's disparities couples them all). ``ii`` sorted. Returns
    ``slot`` (P, P) int64 (block index, -1 where the block is always zero) and ``blocks`` (B, 2)
    (row pose, column pose) in row-major order."""
    codes = []
    bounds = np.flatnonzero(np.r_[True, ii[1:] != ii[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        m = np.unique(np.r_[ii[a] - t0, jj[a:b] - t0])
        m = m[(m >= 0) & (m < P)]
        if m.size:
            codes.append((m[:, None] * P + m[None, :]).ravel())
    codes = np.unique(np.concatenate(codes)) if codes else np.zeros(0, np.int64)
    slot = np.full(P * P, -1, np.int64)
    slot[codes] = np.arange(codes.size)
    return slot.reshape(P, P), np.stack([codes // P, codes % P], axis=1)


def _solve_block_sparse(Hb: np.ndarray, blocks: np.ndarray, P: int, g: np.ndarray, ep: float,
                        lm: float) -> torch.Tensor | None:
    """The damped reduced system from its non-zero 6x6 blocks, symmetrised as the dense path
    does, solved by scipy's sparse LU; None on failure."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    r6 = np.arange(6)
    rows = np.broadcast_to(blocks[:, 0, None, None] * 6 + r6[None, :, None], Hb.shape).ravel()
    cols = np.broadcast_to(blocks[:, 1, None, None] * 6 + r6[None, None, :], Hb.shape).ravel()
    A = sp.coo_matrix((Hb.ravel(), (rows, cols)), shape=(6 * P, 6 * P)).tocsc()
    A = 0.5 * (A + A.T)
    A = (A + sp.diags(ep + lm * A.diagonal())).tocsc()
    try:
        x = spla.spsolve(A, g)
    except Exception:  # pragma: no cover - singular
        return None
    if not np.all(np.isfinite(x)):
        return None
    return torch.from_numpy(np.asarray(x, dtype=np.float64))


def _solve_pose_system(S: torch.Tensor, g: torch.Tensor) -> torch.Tensor | None:
    """Solve S dx = g in float64 by dense Cholesky; None on failure."""
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) != 0:
        return None
    return torch.cholesky_solve(g[:, None], L)[:, 0]


def _kernel_inputs(target: torch.Tensor, weight: torch.Tensor, intr: torch.Tensor, h: int, w: int):
    """float64 (E, N, 2) target / weight arrays and the normalised grid coordinates xn, yn (N,) that
    :func:`.kernels.edge_terms` reads."""
    N = h * w
    E = target.shape[0]
    tgt = np.ascontiguousarray(target.detach().to("cpu", torch.float64).reshape(E, N, 2).numpy())
    wgt = np.ascontiguousarray(weight.detach().to("cpu", torch.float64).reshape(E, N, 2).numpy())
    g = coords_grid(h, w, torch.float64).reshape(N, 2)
    xn = ((g[:, 0] - intr[2]) / intr[0]).contiguous().numpy()
    yn = ((g[:, 1] - intr[3]) / intr[1]).contiguous().numpy()
    return tgt, wgt, xn, yn


def dense_ba(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
             weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, t0: int, t1: int,
             opts: BAOptions | None = None, eta: float | torch.Tensor | None = None,
             fix_disps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, BAInfo]:
    """Eq. (2): damped Gauss-Newton over poses ``[t0, t1)`` and all source disparities.

    poses (K, 4, 4) world-to-camera, disps (K, h, w), target (E, h, w, 2) grid coordinates,
    weight (E, h, w, 2) confidences in [0, 1] (scaled by ``opts.weight_scale`` = DROID's 0.001),
    ``opts`` the solver settings (iterations, damping, Huber threshold, sparse switch), ``eta``
    disparity damping (scalar or (K, h, w); ``opts.disp_damping`` when None), ``fix_disps`` bool
    (K,) frames whose disparity stays fixed. Returns new (poses, disps) in float64 and a
    :class:`BAInfo`. The per-pixel terms come from the fused kernel :func:`.kernels.edge_terms`.
    """
    from tomgs_recon.tracking.kernels import edge_terms, schur_back, schur_reduce

    opts = opts or BAOptions()
    iters, lm, ep = opts.ba_iters, opts.lm, opts.ep
    eta = opts.disp_damping if eta is None else eta
    poses = poses.to(torch.float64).clone()
    disps = disps.to(torch.float64).clone()
    intr = intr.to(torch.float64)
    K, h, w = disps.shape
    N = h * w
    P = max(0, t1 - t0)
    order = torch.argsort(ii, stable=True)
    ii, jj = ii[order].contiguous(), jj[order].contiguous()
    E = ii.numel()
    tgt, wgt, xn, yn = _kernel_inputs(target, weight, intr, h, w)
    order_np = order.numpy().astype(np.int64)
    eta_t = torch.as_tensor(eta, dtype=torch.float64)
    eta_t = eta_t.reshape(K, N) if eta_t.numel() == K * N else eta_t.expand(K, N)
    intr_np = intr.contiguous().numpy()
    ii_np = ii.numpy().astype(np.int64)
    jj_np = jj.numpy().astype(np.int64)
    delta = float(opts.robust_delta) if opts.robust_delta else 0.0
    Hjj_n, gj_n = np.zeros((E, 6, 6)), np.zeros((E, 6))
    Cz_n, gzz_n, Bj_n = np.zeros((E, N)), np.zeros((E, N)), np.zeros((E, N, 6))
    Hjj, gj, Cz, gzz = (torch.from_numpy(a) for a in (Hjj_n, gj_n, Cz_n, gzz_n))
    pi, pj = ii - t0, jj - t0
    mi = (pi >= 0) & (pi < P)
    mj = (pj >= 0) & (pj < P)
    any_i, any_j = bool(mi.any()), bool(mj.any())
    rms0 = rms1 = float("inf")
    vfrac = 0.0
    solved = True
    # large graphs keep only the pose blocks that can be non-zero: the dense (6P)^2 system is
    # ~350 MB per copy at 1100 keyframes, while each pose couples to a few dozen others
    sparse = P > opts.sparse_threshold
    if sparse:
        slot, blocks = block_pattern(ii_np, jj_np, int(t0), P)
    else:
        slot, blocks = np.arange(P * P, dtype=np.int64).reshape(P, P), None
    n_blocks = P * P if blocks is None else len(blocks)
    slot_t = torch.from_numpy(slot)
    for it in range(iters + 1):
        Tji = relative_poses(poses, ii, jj)
        jac = it < iters
        wrr, wsum, npos = edge_terms(np.ascontiguousarray(Tji.numpy()), disps.reshape(K, N).numpy(), ii_np,
                                     order_np, xn, yn, tgt, wgt, intr_np, float(opts.weight_scale), delta, jac,
                                     Hjj_n, gj_n, Cz_n, gzz_n, Bj_n)
        rms = float(np.sqrt(wrr / wsum)) if wsum > 0 else float("inf")
        if it == 0:
            rms0 = rms
            vfrac = npos / (E * N * 2) if E * N else 0.0
        if it == iters:
            rms1 = rms
            break
        C = torch.zeros(K, N, dtype=torch.float64).index_add_(0, ii, Cz)
        gz = torch.zeros(K, N, dtype=torch.float64).index_add_(0, ii, gzz)
        Hb = torch.zeros(n_blocks, 6, 6, dtype=torch.float64)
        H4 = None if sparse else Hb.view(P, P, 6, 6)
        g4 = torch.zeros(P, 6, dtype=torch.float64)
        if any_i or any_j:
            # closed form via J_i = -J_j Ad(T_ji): only the 6-wide J_j moments per pixel
            Ad = se3_adjoint(Tji)                             # E 6 6
            AdT = Ad.transpose(1, 2)
            Hij = -torch.bmm(AdT, Hjj)                        # J_i^T W J_j
            Hii = -torch.bmm(Hij, Ad)
            gi = -torch.bmm(AdT, gj[..., None])[..., 0]
            for p1, p2, m, B in ((pi, pi, mi, Hii), (pi, pj, mi & mj, Hij),
                                  (pj, pi, mj & mi, Hij.transpose(1, 2)), (pj, pj, mj, Hjj)):
                if not bool(m.any()):
                    continue
                if sparse:
                    Hb.index_add_(0, slot_t[p1[m], p2[m]], B[m])
                else:
                    H4.index_put_((p1[m], p2[m]), B[m], accumulate=True)
            if any_i:
                g4.index_put_((pi[mi],), gi[mi], accumulate=True)
            if any_j:
                g4.index_put_((pj[mj],), gj[mj], accumulate=True)
        C = C + eta_t
        if fix_disps is not None:
            C[fix_disps] = 1e30
        invC = 1.0 / C
        q = gz * invC
        Bs = np.zeros((K, N, 6))
        if any_i or any_j:
            schur_reduce(Bj_n, np.ascontiguousarray(Ad.numpy()), ii_np, jj_np, int(t0), P,
                         np.ascontiguousarray(invC.numpy()), np.ascontiguousarray(q.numpy()),
                         slot, Hb.numpy(), g4.numpy(), Bs)
        dx = torch.zeros(P, 6, dtype=torch.float64)
        if P > 0:
            if sparse:
                sol = _solve_block_sparse(Hb.numpy(), blocks, P, g4.reshape(-1).numpy(), ep, lm)
            else:
                S = H4.permute(0, 2, 1, 3).reshape(6 * P, 6 * P)
                S = 0.5 * (S + S.T)
                d = torch.diagonal(S)
                S = S + torch.diag(ep + lm * d)
                sol = _solve_pose_system(S, g4.reshape(-1))
            if sol is None:
                solved = False
            else:
                dx = sol.reshape(P, 6)
        back = torch.zeros(K, N, dtype=torch.float64)
        if any_i or any_j:
            schur_back(Bj_n, Bs, ii_np, jj_np, int(t0), P, np.ascontiguousarray(dx.numpy()), back.numpy())
        dz = (gz - back) * invC
        if fix_disps is not None:
            dz[fix_disps] = 0
        if P > 0:
            poses[t0:t1] = se3_exp(dx) @ poses[t0:t1]
        disps = (disps + dz.reshape(K, h, w)).clamp_min(DISP_MIN)
    return poses, disps, BAInfo(rms0, rms1, vfrac, solved)


def motion_terms(kf_poses: torch.Tensor, kf_disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
                 weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, n_frames: int,
                 weight_scale: float = 1e-3, robust_delta: float | None = None):
    """Motion-only eq. (2) normal equations: a function ``terms(frame_poses) -> (H (F, 6, 6), g (F, 6))``
    of the poses of (non-key)frames ``jj`` against fixed keyframes ``ii`` (poses and disparities
    fixed), ``H dx = g`` being the Gauss-Newton system of a left perturbation ``exp(dx) T_cw`` of
    each frame (the per-pixel terms come from :func:`.kernels.edge_terms`)."""
    from tomgs_recon.tracking.kernels import edge_terms

    kf_poses = kf_poses.to(torch.float64)
    K = kf_poses.shape[0]
    intr = intr.to(torch.float64)
    h, w = kf_disps.shape[1:]
    N, E = h * w, ii.numel()
    tgt, wgt, xn, yn = _kernel_inputs(target, weight, intr, h, w)
    disps = np.ascontiguousarray(kf_disps.to(torch.float64).reshape(K, N).numpy())
    ii_np = ii.numpy().astype(np.int64)
    order = np.arange(E, dtype=np.int64)
    delta = float(robust_delta) if robust_delta else 0.0
    intr_np = intr.contiguous().numpy()
    Hjj_n, gj_n = np.zeros((E, 6, 6)), np.zeros((E, 6))
    Cz, gzz, Bj = np.zeros((E, N)), np.zeros((E, N)), np.zeros((E, N, 6))
    kf_inv = se3_inv(kf_poses[ii])

    def terms(frame_poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Tji = frame_poses.to(torch.float64)[jj] @ kf_inv
        edge_terms(np.ascontiguousarray(Tji.numpy()), disps, ii_np, order, xn, yn, tgt, wgt,
                   intr_np, float(weight_scale), delta, True, Hjj_n, gj_n, Cz, gzz, Bj)
        Hf = torch.zeros(n_frames, 6, 6, dtype=torch.float64).index_add_(0, jj, torch.from_numpy(Hjj_n))
        gf = torch.zeros(n_frames, 6, dtype=torch.float64).index_add_(0, jj, torch.from_numpy(gj_n))
        return Hf, gf

    return terms


def motion_only_ba(kf_poses: torch.Tensor, kf_disps: torch.Tensor, frame_poses: torch.Tensor,
                   intr: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, ii: torch.Tensor,
                   jj: torch.Tensor, opts: BAOptions | None = None,
                   prior: torch.Tensor | None = None, prior_weight: float = 0.0) -> torch.Tensor:
    """Motion-only eq. (2): refine the poses of (non-key)frames ``jj`` against fixed keyframes
    ``ii`` (poses and disparities fixed); ``opts.ba_iters`` batched 6x6 damped Gauss-Newton systems
    per frame with the damping, confidence scale and Huber threshold of ``opts``
    (DROID's trajectory filler, docs/odometry.md §2.5; terms from :func:`motion_terms`). With ``prior``
    (F, 4, 4) and ``prior_weight`` > 0 each frame's system gets a diagonal pose prior towards
    ``prior``, ``prior_weight`` times the diagonal of its own data Hessian."""
    opts = opts or BAOptions()
    lm, ep = opts.lm, opts.ep
    frame_poses = frame_poses.to(torch.float64).clone()
    F = frame_poses.shape[0]
    terms = motion_terms(kf_poses, kf_disps, intr, target, weight, ii, jj, F, opts.weight_scale,
                         opts.robust_delta)
    for _ in range(opts.ba_iters):
        Hf, gf = terms(frame_poses)
        d = torch.diagonal(Hf, dim1=-2, dim2=-1)
        if prior is not None and prior_weight > 0:
            # pose prior: prior_weight x the data's own diagonal curvature, towards ``prior``
            lam = prior_weight * d
            gf = gf + lam * se3_log(prior.to(torch.float64) @ se3_inv(frame_poses))
            Hf = Hf + torch.diag_embed(lam)
            d = torch.diagonal(Hf, dim1=-2, dim2=-1)
        Hf = Hf + torch.diag_embed(ep + lm * d)
        L, info = torch.linalg.cholesky_ex(Hf)
        ok = info == 0
        dx = torch.zeros(F, 6, dtype=torch.float64)
        if bool(ok.any()):
            dx[ok] = torch.cholesky_solve(gf[ok][..., None], L[ok])[..., 0]
        frame_poses = se3_exp(dx) @ frame_poses
    return frame_poses


def disparity_terms(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
                    weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, weight_scale: float = 1e-3,
                    robust_delta: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparity-only eq. (2) normal equations (poses fixed): per source keyframe and grid pixel
    ``C = sum_e J_z^T W J_z`` and ``g = sum_e J_z^T W r`` (K, h, w), with the (Huber-)weighted
    confidences of :func:`dense_ba`, from the fused kernel :func:`.kernels.edge_terms`."""
    from tomgs_recon.tracking.kernels import edge_terms

    poses = poses.to(torch.float64)
    intr = intr.to(torch.float64)
    K, h, w = disps.shape
    N, E = h * w, ii.numel()
    tgt, wgt, xn, yn = _kernel_inputs(target, weight, intr, h, w)
    Tji = relative_poses(poses, ii, jj)
    Hjj, gj = np.zeros((E, 6, 6)), np.zeros((E, 6))
    Cz, gzz, Bj = np.zeros((E, N)), np.zeros((E, N)), np.zeros((E, N, 6))
    edge_terms(np.ascontiguousarray(Tji.numpy()), np.ascontiguousarray(disps.to(torch.float64).reshape(K, N).numpy()),
               ii.numpy().astype(np.int64), np.arange(E, dtype=np.int64), xn, yn, tgt, wgt,
               intr.contiguous().numpy(), float(weight_scale), float(robust_delta) if robust_delta else 0.0,
               True, Hjj, gj, Cz, gzz, Bj)
    C = torch.zeros(K, N, dtype=torch.float64).index_add_(0, ii, torch.from_numpy(Cz))
    gz = torch.zeros(K, N, dtype=torch.float64).index_add_(0, ii, torch.from_numpy(gzz))
    return C.reshape(K, h, w), gz.reshape(K, h, w)
