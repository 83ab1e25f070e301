"""Trajectory filler (DROID-SLAM ``trajectory_filler.py``, docs/odometry.md §2.5): pose every frame.

Keyframes keep their optimised pose. Every other frame t gets the se(3) interpolation in time
between the keyframes around it, ``exp(a log(P_t1 P_t0^-1)) P_t0`` with ``a = (tau - tau0) /
(tau1 - tau0)`` (constant-velocity extrapolation after the last keyframe), then -- unless it is a
frozen / no-information frame -- a motion-only refinement against both keyframes (edges
keyframe -> frame, keyframe poses and disparities fixed). Frames are refined in chunks of whole
keyframe intervals (at least ``chunk`` frames), jointly: their motion-only systems are coupled by
a constant-velocity prior over consecutive frames (:func:`acceleration_prior`, project addition),
with the keyframes and already refined frames as fixed ends. Refining each frame on its own, as
DROID does, leaves per-frame jitter from the flow errors of the short keyframe-to-frame motions;
a prior towards the interpolation would remove the jitter but pull every frame back towards the
interpolation's error (bench/RESULTS.md, "filler with an acceleration prior").
A refinement whose residual is not healthy falls back to the interpolation (counted).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp, se3_inv, se3_log
from tomgs_recon.tracking.ba import BAOptions, motion_only_ba, motion_terms, robust_weights
from tomgs_recon.tracking.graph import FactorGraph
from tomgs_recon.tracking.projective import projective_transform


@dataclass
class FillerConfig:
    """Filler parameters (DROID values where cited)."""

    refine: bool = True
    """motion-only refinement after interpolation"""
    updates: int = 6
    """operator updates per chunk (DROID 6, GlORIE 12)"""
    chunk: int = 16
    """frames per batch (DROID 16)"""
    ba: BAOptions = field(default_factory=lambda: BAOptions(ba_iters=1))
    """Solver of each update: one Gauss-Newton iteration, frontend damping and Huber threshold."""
    max_rms: float = 1.5
    """grid px: refined residual above this -> keep the interpolation"""
    min_weight: float = 0.02
    """mean grid confidence below this -> keep the interpolation"""
    smooth_weight: float = 300.0
    """Acceleration prior (:func:`acceleration_prior`) over a chunk's frames and the keyframes around
    them, this times the chunk's median diagonal data curvature (0 = off: each frame refined on its
    own, as DROID). Project choice, bench/RESULTS.md "filler with an acceleration prior"."""
    tail_prior_weight: float = 10.0
    """Frames after the last keyframe (only when ``FrontendConfig.final_keyframe`` could not add one;
    with ``smooth_weight`` > 0): one keyframe and one side of the acceleration prior constrain them,
    so they also get a prior towards the constant-velocity extrapolation, this times their data
    curvature. Project choice, bench/RESULTS.md "filler tail prior"."""


def interpolate_poses(kf_frames: np.ndarray, kf_poses: torch.Tensor, timestamps: np.ndarray,
                      frames: np.ndarray) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Interpolated T_cw (F, 4, 4) for ``frames`` plus their bracketing keyframe positions."""
    kf_t = timestamps[kf_frames]
    t = timestamps[frames]
    k1 = np.searchsorted(kf_t, t, side="right")          # first keyframe after t
    k0 = np.clip(k1 - 1, 0, len(kf_frames) - 1)
    k1c = np.clip(k1, 0, len(kf_frames) - 1)
    K = len(kf_frames)
    out = torch.zeros(len(frames), 4, 4, dtype=torch.float64)
    for n in range(len(frames)):
        a, b = int(k0[n]), int(k1c[n])
        if t[n] < kf_t[0]:               # before the first keyframe: hold it
            out[n] = kf_poses[0]
        elif k1[n] >= K:                 # after the last: constant velocity of the last pair
            if K >= 2:
                dt = max(kf_t[-1] - kf_t[-2], 1e-6)
                v = se3_log(kf_poses[-1] @ se3_inv(kf_poses[-2])) / dt
                out[n] = se3_exp(v * (t[n] - kf_t[-1])) @ kf_poses[-1]
            else:
                out[n] = kf_poses[-1]
        else:
            alpha = (t[n] - kf_t[a]) / max(kf_t[b] - kf_t[a], 1e-9)
            d = se3_log(kf_poses[b] @ se3_inv(kf_poses[a]))
            out[n] = se3_exp(d * alpha) @ kf_poses[a]
    return out, k0, k1c


def _chunks(todo: list[int], k0: np.ndarray, size: int) -> list[list[int]]:
    """Consecutive groups of whole keyframe intervals (frames with the same keyframe before them),
    each at least ``size`` frames unless it is the last: a chunk's frames all lie between keyframes
    or already refined frames, never next to frames a later chunk refines."""
    out: list[list[int]] = []
    cur: list[int] = []
    for n, m in enumerate(todo):
        if cur and len(cur) >= size and k0[m] != k0[todo[n - 1]]:
            out.append(cur)
            cur = []
        cur.append(m)
    if cur:
        out.append(cur)
    return out


def _triples(free: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(M, 3) consecutive frame triples (a, a+1, a+2) whose frames are all free or known and at
    least one free; frames neither free nor known (no-information frames, later chunks) break the chain."""
    N = len(known)
    ok = free | known
    lo = max(int(np.flatnonzero(free).min()) - 2, 0)
    hi = min(int(np.flatnonzero(free).max()) + 2, N - 1)
    a = np.arange(lo, hi - 1)
    m = ok[a] & ok[a + 1] & ok[a + 2] & (free[a] | free[a + 1] | free[a + 2])
    a = a[m]
    return np.stack([a, a + 1, a + 2], 1)


def acceleration_prior(T_cw: torch.Tensor, timestamps: np.ndarray, triples: np.ndarray,
                       dt_ref: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-velocity (zero-acceleration) residuals of frame triples (a, b, c) and their
    linearisation: with the relative motions ``V_ba = log(T_b T_a^-1)`` (camera-to-camera, i.e.
    body-frame velocity times time),

        r_abc = dt_ref * ( V_cb / (t_c - t_b) - V_ba / (t_b - t_a) )          (6,)

    the change of body-frame velocity over one reference frame interval ``dt_ref``. Under left
    perturbations ``T <- exp(x) T`` and small inter-frame motion, ``r ~ r0 + c_a x_a + c_b x_b +
    c_c x_c`` with ``c = dt_ref * (1/dt_ba, -(1/dt_ba + 1/dt_cb), 1/dt_cb)`` (the adjoint of the
    inter-frame motion taken as identity). Returns r0 (M, 6) and c (M, 3)."""
    a, b, c = (torch.as_tensor(triples[:, k]) for k in range(3))
    ts = torch.as_tensor(timestamps, dtype=torch.float64)
    dt1 = (ts[b] - ts[a]).clamp_min(1e-9)
    dt2 = (ts[c] - ts[b]).clamp_min(1e-9)
    v1 = se3_log(T_cw[b] @ se3_inv(T_cw[a]))
    v2 = se3_log(T_cw[c] @ se3_inv(T_cw[b]))
    r0 = dt_ref * (v2 / dt2[:, None] - v1 / dt1[:, None])
    coef = dt_ref * torch.stack([1 / dt1, -(1 / dt1 + 1 / dt2), 1 / dt2], 1)
    return r0, coef


def smoothed_step(Hf: torch.Tensor, gf: torch.Tensor, T_all: torch.Tensor, frames: np.ndarray,
                  free: np.ndarray, known: np.ndarray, timestamps: np.ndarray, dt_ref: float,
                  weight: float, lm: float, ep: float) -> torch.Tensor | None:
    """One damped Gauss-Newton step of all ``frames`` jointly: their motion-only data systems
    (Hf, gf) plus :func:`acceleration_prior` over every usable triple, information ``weight`` x the
    median diagonal data curvature of the frames (per component). Returns dx (F, 6) or None."""
    F = len(frames)
    pos = -np.ones(len(free), dtype=np.int64)
    pos[frames] = np.arange(F)
    lam = weight * torch.diagonal(Hf, dim1=-2, dim2=-1).median(0).values     # (6,)
    D = torch.zeros(F, F, 6, dtype=torch.float64)        # diagonal 6x6 blocks of the prior's Hessian
    G = torch.zeros(F, 6, dtype=torch.float64)
    tri = _triples(free, known)
    if len(tri):
        r0, coef = acceleration_prior(T_all, timestamps, tri, dt_ref)
        p = torch.as_tensor(pos[tri])                    # (M, 3) position in ``frames`` or -1
        for k1 in range(3):
            m1 = p[:, k1] >= 0
            G.index_put_((p[m1, k1],), -coef[m1, k1, None] * lam * r0[m1], accumulate=True)
            for k2 in range(3):
                m = m1 & (p[:, k2] >= 0)
                D.index_put_((p[m, k1], p[m, k2]), (coef[m, k1] * coef[m, k2])[:, None] * lam, accumulate=True)
    H = (torch.block_diag(*Hf).reshape(F, 6, F, 6) + torch.diag_embed(D).permute(0, 2, 1, 3)).reshape(6 * F, 6 * F)
    g = (gf + G).reshape(-1)
    d = torch.diagonal(H)
    H = H + torch.diag(ep + lm * d)
    L, info = torch.linalg.cholesky_ex(H)
    if int(info) != 0:
        return None
    return torch.cholesky_solve(g[:, None], L)[:, 0].reshape(F, 6)


def fill_trajectory(graph: FactorGraph, images: np.ndarray, timestamps: np.ndarray,
                    no_info: np.ndarray, cfg: FillerConfig, progress=None) -> tuple[torch.Tensor, dict]:
    """T_cw (N, 4, 4) for every frame; ``no_info`` marks frozen/constant frames (interpolated only)."""
    N = len(images)
    kf_frames = np.asarray(graph.frames)
    T = torch.zeros(N, 4, 4, dtype=torch.float64)
    T[kf_frames] = graph.poses
    others = np.array([t for t in range(N) if t not in set(kf_frames.tolist())], dtype=np.int64)
    stats = {"filled": int(len(others)), "refined": 0, "fallback": 0}
    if len(others) == 0:
        return T, stats
    interp, k0, k1 = interpolate_poses(kf_frames, graph.poses, timestamps, others)
    T[others] = interp
    if not cfg.refine:
        return T, stats
    op = graph.op
    known = np.zeros(N, bool)
    known[kf_frames] = True
    dt_ref = float(np.median(np.diff(timestamps))) if N > 1 else 1.0
    tail = others > kf_frames.max()
    todo = [n for n in range(len(others)) if not no_info[others[n]]]
    for sel in _chunks(todo, k0, cfg.chunk):
        fr = others[sel]
        ids = [-(int(f) + 1) for f in fr]            # negative slot ids: never keyframe slots
        op.add_frames(ids, images[fr], graph.mask)
        ii_l, jj_l = [], []
        for q, n in enumerate(sel):
            for kpos in {int(k0[n]), int(k1[n])}:
                ii_l.append(kpos)
                jj_l.append(q)
        ii = torch.tensor(ii_l)
        jj = torch.tensor(jj_l)
        poses_f = interp[sel].clone()
        sl_i = torch.tensor([graph.slots[k] for k in ii_l])
        sl_j = torch.tensor([ids[q] for q in jj_l])
        free = np.zeros(N, bool)
        free[fr] = True
        for _ in range(cfg.updates):
            allp = torch.cat([graph.poses, poses_f])
            dd = torch.cat([graph.disps, torch.ones((len(sel),) + graph.disps.shape[1:], dtype=torch.float64)])
            coords, _ = projective_transform(allp, dd, graph.intr, ii, jj + graph.K)
            out = op.step(sl_i, sl_j, coords.to(torch.float32))
            if cfg.smooth_weight > 0:
                terms = motion_terms(graph.poses, graph.disps, graph.intr, out.target, out.weight, ii, jj,
                                     len(sel), robust_delta=cfg.ba.robust_delta)
                for _ in range(cfg.ba.ba_iters):
                    Hf, gf = terms(poses_f)
                    pw = torch.where(torch.as_tensor(tail[sel]), cfg.tail_prior_weight, 0.0)
                    if bool((pw > 0).any()):
                        lamp = pw[:, None].to(torch.float64) * torch.diagonal(Hf, dim1=-2, dim2=-1)
                        gf = gf + lamp * se3_log(interp[sel] @ se3_inv(poses_f))
                        Hf = Hf + torch.diag_embed(lamp)
                    T[fr] = poses_f
                    dx = smoothed_step(Hf, gf, T, fr, free, known, timestamps, dt_ref, cfg.smooth_weight,
                                       cfg.ba.lm, cfg.ba.ep)
                    if dx is None:
                        break
                    poses_f = se3_exp(dx) @ poses_f
            else:
                poses_f = motion_only_ba(graph.poses, graph.disps, poses_f, graph.intr, out.target, out.weight,
                                         ii, jj, cfg.ba)
        # health check per frame
        allp = torch.cat([graph.poses, poses_f])
        coords, valid = projective_transform(allp, dd, graph.intr, ii, jj + graph.K)
        r = out.target.to(torch.float64) - coords
        r = torch.where(valid[..., None], r, torch.zeros_like(r))
        w = out.weight[..., 0].to(torch.float64) * valid * robust_weights(r, cfg.ba.robust_delta)
        num = (w * (r * r).sum(-1)).sum((1, 2))
        den = w.sum((1, 2))
        num_f = torch.zeros(len(sel), dtype=torch.float64).index_add_(0, jj, num)
        den_f = torch.zeros(len(sel), dtype=torch.float64).index_add_(0, jj, den)
        cnt = torch.zeros(len(sel), dtype=torch.float64).index_add_(0, jj, torch.ones(len(jj), dtype=torch.float64))
        rms = torch.sqrt(num_f / den_f.clamp_min(1e-12) / 2)
        meanw = den_f / (cnt * graph.h * graph.w)
        ok = (rms < cfg.max_rms) & (meanw > cfg.min_weight) & torch.isfinite(poses_f).all(-1).all(-1)
        for q, f in enumerate(fr):
            if bool(ok[q]):
                T[f] = poses_f[q]
                stats["refined"] += 1
            else:
                T[f] = interp[sel[q]]
                stats["fallback"] += 1
        known[fr] = True
        op.remove_frames(ids)
        if progress is not None:
            progress(len(sel))
    return T, stats
