"""Trajectory filler (DROID-SLAM ``trajectory_filler.py``, odometry.md § 2.5): pose every frame.

Keyframes keep their optimised pose. Every other frame t gets the se(3) interpolation in time
between the keyframes around it, ``exp(a log(P_t1 P_t0^-1)) P_t0`` with ``a = (tau - tau0) /
(tau1 - tau0)`` (constant-velocity extrapolation after the last keyframe), then -- unless it is a
frozen / no-information frame -- a motion-only refinement against both keyframes (edges
keyframe -> frame, keyframe poses and disparities fixed), in chunks of ``chunk`` frames, with a
weak pose prior towards the interpolation (``prior_weight``; the flow of the small keyframe-to-frame
motions is biased short, and without the prior the refinement can end further from the truth than
the interpolation it started from).
A refinement whose residual is not healthy falls back to the interpolation (counted).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp, se3_inv, se3_log
from tomgs_recon.tracking.ba import motion_only_ba, robust_weights
from tomgs_recon.tracking.graph import FactorGraph
from tomgs_recon.tracking.projective import projective_transform


@dataclass
class FillerConfig:
    """Filler parameters (DROID values where cited)."""

    refine: bool = True        # motion-only refinement after interpolation
    updates: int = 6           # operator updates per chunk (DROID 6, GlORIE 12)
    ba_iters: int = 1          # Gauss-Newton iterations per update
    chunk: int = 16            # frames per batch (DROID 16)
    lm: float = 1e-4           # damping (frontend values)
    ep: float = 0.1
    max_rms: float = 1.5       # grid px: refined residual above this -> keep the interpolation
    min_weight: float = 0.02   # mean grid confidence below this -> keep the interpolation
    robust_delta: float | None = 1.0
    # pose prior towards the se(3) interpolation, prior_weight x the data term's own diagonal
    # curvature per frame (0 = DROID's filler). Simulated 320x256 room, 120 frames, ATE % of path
    # 0 -> 0.3 (seeds 0/1/2): smooth 0.55/1.47/1.22 -> 0.53/1.06/0.64, aggressive 1.25/2.42/1.99
    # -> 1.18/2.49/1.35 (project bench; 0.6 and 1.0 gave similar sums but hurt smooth seed 0;
    # measured before the DIS initial-flow fix in flow_operator.DenseFlow.flow)
    prior_weight: float = 0.3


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
    todo = [n for n in range(len(others)) if not no_info[others[n]]]
    for s in range(0, len(todo), cfg.chunk):
        sel = todo[s:s + cfg.chunk]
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
        for _ in range(cfg.updates):
            allp = torch.cat([graph.poses, poses_f])
            dd = torch.cat([graph.disps, torch.ones((len(sel),) + graph.disps.shape[1:], dtype=torch.float64)])
            coords, _ = projective_transform(allp, dd, graph.intr, ii, jj + graph.K)
            out = op.step(sl_i, sl_j, coords.to(torch.float32))
            poses_f = motion_only_ba(graph.poses, graph.disps, poses_f, graph.intr, out.target, out.weight,
                                     ii, jj, iters=cfg.ba_iters, lm=cfg.lm, ep=cfg.ep,
                                     robust_delta=cfg.robust_delta, prior=interp[sel],
                                     prior_weight=cfg.prior_weight)
        # health check per frame
        allp = torch.cat([graph.poses, poses_f])
        coords, valid = projective_transform(allp, dd, graph.intr, ii, jj + graph.K)
        r = out.target.to(torch.float64) - coords
        r = torch.where(valid[..., None], r, torch.zeros_like(r))
        w = out.weight[..., 0].to(torch.float64) * valid * robust_weights(r, cfg.robust_delta)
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
                stats["fallback"] += 1
        op.remove_frames(ids)
        if progress is not None:
            progress(len(sel))
    return T, stats
