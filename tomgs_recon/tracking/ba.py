"""Dense bundle adjustment over keyframe poses and 1/8-grid disparities, eq. (2) of the paper:

    E(G, d) = sum_(i,j) || p*_ij - Pi(G_ij o Pi^-1(p_i, d_i)) ||^2_{Sigma_ij},  Sigma_ij = diag(w_ij)

solved by damped Gauss-Newton (DROID-SLAM's ``ba`` kernel, odometry.md § 2.4): 6x6 pose blocks per
edge, a diagonal disparity block per pixel, the Schur complement ``S = H - E C^-1 E^T`` solved
in float64 (dense Cholesky, or scipy's sparse LU for large graphs), pose damping
``diag += ep + lm * diag``, disparity damping ``C += eta``, left retraction ``G <- exp(dx) G``.
Only poses with index in ``[t0, t1)`` move; every source frame's disparity is updated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_adjoint, se3_exp
from tomgs_recon.tracking.projective import projective_transform, relative_poses

DISP_MIN = 1e-3  # DROID clamps disparities at 0.001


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


def _solve_pose_system(S: torch.Tensor, g: torch.Tensor, sparse_threshold: int) -> torch.Tensor | None:
    """Solve S dx = g in float64; dense Cholesky or scipy sparse LU; None on failure."""
    n = S.shape[0]
    if n // 6 > sparse_threshold:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla
        A = sp.csc_matrix(S.numpy())
        try:
            x = spla.spsolve(A, g.numpy())
        except Exception:  # pragma: no cover - singular
            return None
        if not np.all(np.isfinite(x)):
            return None
        return torch.from_numpy(np.asarray(x, dtype=np.float64))
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) != 0:
        return None
    return torch.cholesky_solve(g[:, None], L)[:, 0]


def _schur_subtract(H4: torch.Tensor, src: torch.Tensor, pose: torch.Tensor, B: torch.Tensor,
                    invC: torch.Tensor) -> None:
    """H4[p, q] -= sum_n B_t[n] B_u[n]^T / C[src, n] over term pairs (t, u) sharing a source frame:
    the E C^-1 E^T part of the Schur complement, one batched matmul per source frame group."""
    order = torch.argsort(src, stable=True)
    src, pose, B = src[order], pose[order], B[order]
    uniq, counts = torch.unique_consecutive(src, return_counts=True)
    F, Tm = uniq.numel(), int(counts.max())
    N = B.shape[1]
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(src.numel()) - torch.repeat_interleave(start, counts)
    grp = torch.repeat_interleave(torch.arange(F), counts)
    G = torch.zeros(F, Tm, N, 6, dtype=B.dtype)
    G[grp, slot] = B
    Gs = G * invC[uniq][:, None, :, None]
    M = torch.bmm(Gs.permute(0, 1, 3, 2).reshape(F, Tm * 6, N), G
                  .permute(0, 2, 1, 3).reshape(F, N, Tm * 6))
    M = M.reshape(F, Tm, 6, Tm, 6).permute(0, 1, 3, 2, 4)       # F Tm Tm 6 6
    P_ = torch.full((F, Tm), -1, dtype=torch.long)
    P_[grp, slot] = pose
    a, b = torch.meshgrid(torch.arange(Tm), torch.arange(Tm), indexing="ij")
    pa = P_[:, a.reshape(-1)]
    pb = P_[:, b.reshape(-1)]
    Mv = M.reshape(F, Tm * Tm, 6, 6)
    ok = (pa >= 0) & (pb >= 0)
    H4.index_put_((pa[ok], pb[ok]), -Mv[ok], accumulate=True)


def dense_ba(poses: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, target: torch.Tensor,
             weight: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, t0: int, t1: int,
             iters: int = 2, lm: float = 1e-4, ep: float = 0.1, eta: float | torch.Tensor = 1e-3,
             weight_scale: float = 1e-3, robust_delta: float | None = None,
             fix_disps: torch.Tensor | None = None, sparse_threshold: int = 150,
             chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor, BAInfo]:
    """Eq. (2): damped Gauss-Newton over poses ``[t0, t1)`` and all source disparities.

    poses (K, 4, 4) world-to-camera, disps (K, h, w), target (E, h, w, 2) grid coordinates,
    weight (E, h, w, 2) confidences in [0, 1] (scaled by ``weight_scale`` = DROID's 0.001),
    ``eta`` disparity damping (scalar or (K, h, w)), ``fix_disps`` bool (K,) frames whose
    disparity stays fixed. Returns new (poses, disps) in float64 and a :class:`BAInfo`.
    """
    poses = poses.to(torch.float64).clone()
    disps = disps.to(torch.float64).clone()
    target = target.to(torch.float64)
    weight = weight.to(torch.float64)
    intr = intr.to(torch.float64)
    K, h, w = disps.shape
    N = h * w
    P = max(0, t1 - t0)
    order = torch.argsort(ii, stable=True)
    ii, jj, target, weight = ii[order], jj[order], target[order], weight[order]
    E = ii.numel()
    eta_t = torch.as_tensor(eta, dtype=torch.float64)
    eta_t = eta_t.reshape(K, N) if eta_t.numel() == K * N else eta_t.expand(K, N)
    rms0 = rms1 = float("inf")
    vfrac = 0.0
    solved = True
    # chunk boundaries that never split a source frame's edges (Schur terms stay local)
    bounds = [0]
    if E:
        starts = torch.nonzero(torch.diff(ii) != 0)[:, 0] + 1
        cuts = [0] + starts.tolist() + [E]
        for c in cuts[1:]:
            if c - bounds[-1] >= chunk:
                bounds.append(c)
        if bounds[-1] != E:
            bounds.append(E)
    for it in range(iters + 1):
        H4 = torch.zeros(P, P, 6, 6, dtype=torch.float64)
        g4 = torch.zeros(P, 6, dtype=torch.float64)
        C = torch.zeros(K, N, dtype=torch.float64)
        gz = torch.zeros(K, N, dtype=torch.float64)
        terms = []  # (src, pose var, B[N, 6]) per chunk
        wrr = torch.zeros((), dtype=torch.float64)   # running sums for the weighted RMS
        wsum = torch.zeros((), dtype=torch.float64)
        npos = 0
        for a, b in zip(bounds[:-1], bounds[1:]):
            ei, ej = ii[a:b], jj[a:b]
            if it == iters:                                   # final pass: residuals only
                coords, valid = projective_transform(poses, disps, intr, ei, ej)
            else:
                coords, valid, _, Jj, Jz = projective_transform(poses, disps, intr, ei, ej, jacobian=True)
            r = target[a:b] - coords
            wt = weight[a:b] * valid[..., None] * weight_scale
            r = torch.where(valid[..., None], r, torch.zeros_like(r))
            if robust_delta:
                wt = wt * robust_weights(r, robust_delta)[..., None]
            wrr += (wt * r * r).sum()
            wsum += wt.sum()
            if it == 0:
                npos += int((wt > 0).sum())
            if it == iters:
                continue
            n = b - a
            r = r.reshape(n, N, 2)
            wt = wt.reshape(n, N, 2)
            Jj = Jj.reshape(n, N * 2, 6)
            Jz = Jz.reshape(n, N, 2)
            wJz = wt * Jz
            wx, wy = wJz.unbind(-1)                           # sums over x/y unrolled (faster)
            C.index_add_(0, ei, wx * Jz[..., 0] + wy * Jz[..., 1])
            gz.index_add_(0, ei, wx * r[..., 0] + wy * r[..., 1])
            pi, pj = ei - t0, ej - t0
            mi = (pi >= 0) & (pi < P)
            mj = (pj >= 0) & (pj < P)
            if not bool((mi | mj).any()):
                continue
            # closed form via J_i = -J_j Ad(T_ji): only the 6-wide J_j moments per pixel
            wJ = Jj * wt.reshape(n, N * 2, 1)
            wJt = wJ.transpose(1, 2)                          # n 6 2N
            Hjj = torch.bmm(wJt, Jj)                          # n 6 6
            gj = torch.bmm(wJt, r.reshape(n, N * 2, 1))[..., 0]
            Ad = se3_adjoint(relative_poses(poses, ei, ej))   # n 6 6
            AdT = Ad.transpose(1, 2)
            Hij = -torch.bmm(AdT, Hjj)                        # J_i^T W J_j
            Hii = -torch.bmm(Hij, Ad)
            gi = -torch.bmm(AdT, gj[..., None])[..., 0]
            for p1, p2, m, Hb in ((pi, pi, mi, Hii), (pi, pj, mi & mj, Hij),
                                  (pj, pi, mj & mi, Hij.transpose(1, 2)), (pj, pj, mj, Hjj)):
                if bool(m.any()):
                    H4.index_put_((p1[m], p2[m]), Hb[m], accumulate=True)
            if bool(mi.any()):
                g4.index_put_((pi[mi],), gi[mi], accumulate=True)
            if bool(mj.any()):
                g4.index_put_((pj[mj],), gj[mj], accumulate=True)
            Jx, Jy = Jj.reshape(n, N, 2, 6).unbind(2)
            Bj = Jx * wx[..., None] + Jy * wy[..., None]     # n N 6: J_j^T W J_z
            # pose-i terms of one source frame share (src, pose): sum them before the Schur product
            src_l, pose_l, B_l = [], [], []
            if bool(mi.any()):
                Bi = -torch.bmm(Bj[mi], Ad[mi])               # t N 6
                us, inv = torch.unique(ei[mi], return_inverse=True)
                Bs = torch.zeros(us.numel(), N, 6, dtype=Bi.dtype).index_add_(0, inv, Bi)
                src_l.append(us)
                pose_l.append(us - t0)
                B_l.append(Bs)
            if bool(mj.any()):
                src_l.append(ei[mj])
                pose_l.append(pj[mj])
                B_l.append(Bj[mj])
            terms.append((torch.cat(src_l), torch.cat(pose_l), torch.cat(B_l)))
        rms = float(torch.sqrt(wrr / wsum)) if float(wsum) > 0 else float("inf")
        if it == 0:
            rms0 = rms
            vfrac = npos / (E * N * 2) if E * N else 0.0
        if it == iters:
            rms1 = rms
            break
        C = C + eta_t
        if fix_disps is not None:
            C[fix_disps] = 1e30
        invC = 1.0 / C
        q = gz * invC
        for src, pose, B in terms:
            if src.numel() == 0:
                continue
            g4.index_put_((pose,), -torch.einsum("tna,tn->ta", B, q[src]), accumulate=True)
            _schur_subtract(H4, src, pose, B, invC)
        dx = torch.zeros(P, 6, dtype=torch.float64)
        if P > 0:
            S = H4.permute(0, 2, 1, 3).reshape(6 * P, 6 * P)
            S = 0.5 * (S + S.T)
            d = torch.diagonal(S)
            S = S + torch.diag(ep + lm * d)
            sol = _solve_pose_system(S, g4.reshape(-1), sparse_threshold)
            if sol is None:
                solved = False
            else:
                dx = sol.reshape(P, 6)
        back = torch.zeros(K, N, dtype=torch.float64)
        for src, pose, B in terms:
            if src.numel():
                back.index_add_(0, src, torch.einsum("tna,ta->tn", B, dx[pose]))
        dz = (gz - back) * invC
        if fix_disps is not None:
            dz[fix_disps] = 0
        if P > 0:
            poses[t0:t1] = se3_exp(dx) @ poses[t0:t1]
        disps = (disps + dz.reshape(K, h, w)).clamp_min(DISP_MIN)
    return poses, disps, BAInfo(rms0, rms1, vfrac, solved)


def motion_only_ba(kf_poses: torch.Tensor, kf_disps: torch.Tensor, frame_poses: torch.Tensor,
                   intr: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, ii: torch.Tensor,
                   jj: torch.Tensor, iters: int = 6, lm: float = 1e-4, ep: float = 0.1,
                   weight_scale: float = 1e-3, robust_delta: float | None = None) -> torch.Tensor:
    """Motion-only eq. (2): refine the poses of (non-key)frames ``jj`` against fixed keyframes
    ``ii`` (poses and disparities fixed); one batched 6x6 damped Gauss-Newton system per frame
    (DROID's trajectory filler, odometry.md § 2.5)."""
    kf_poses = kf_poses.to(torch.float64)
    frame_poses = frame_poses.to(torch.float64).clone()
    K = kf_poses.shape[0]
    F = frame_poses.shape[0]
    target = target.to(torch.float64)
    weight = weight.to(torch.float64)
    intr = intr.to(torch.float64)
    disps = torch.cat([kf_disps.to(torch.float64),
                       torch.ones((F,) + kf_disps.shape[1:], dtype=torch.float64)])
    for _ in range(iters):
        poses = torch.cat([kf_poses, frame_poses])
        coords, valid, _, Jj, _ = projective_transform(poses, disps, intr, ii, jj + K, jacobian=True)
        r = target - coords
        wt = weight * valid[..., None] * weight_scale
        r = torch.where(valid[..., None], r, torch.zeros_like(r))
        wt = wt * robust_weights(r, robust_delta)[..., None]
        E = ii.numel()
        Jj = Jj.reshape(E, -1, 2, 6)
        wr = (wt * r).reshape(E, -1, 2)
        wv = wt.reshape(E, -1, 2)
        H = torch.einsum("enka,enk,enkb->eab", Jj, wv, Jj)
        g = torch.einsum("enka,enk->ea", Jj, wr)
        Hf = torch.zeros(F, 6, 6, dtype=torch.float64).index_add_(0, jj, H)
        gf = torch.zeros(F, 6, dtype=torch.float64).index_add_(0, jj, g)
        d = torch.diagonal(Hf, dim1=-2, dim2=-1)
        Hf = Hf + torch.diag_embed(ep + lm * d)
        L, info = torch.linalg.cholesky_ex(Hf)
        ok = info == 0
        dx = torch.zeros(F, 6, dtype=torch.float64)
        if bool(ok.any()):
            dx[ok] = torch.cholesky_solve(gf[ok][..., None], L[ok])[..., 0]
        frame_poses = se3_exp(dx) @ frame_poses
    return frame_poses
