"""Rotation-first start of a new keyframe (all optional, ``FrontendConfig``).

A new keyframe starts from a constant disparity. In a fast pan, the first updates of the dense BA
can then explain part of the yaw by a sideways step: with a flat depth a small rotation and a small
translation move the image alike. The remedies here:

* :func:`rotation_pose` / :func:`flow_rotation` (``rotation_start``): the candidate's rotation fitted
  to the motion filter's flow from the newest keyframe (whose depth is already estimated) with the
  camera centre held at the motion model's; for a segment's second keyframe (identity guess, flat
  anchor) it is the pure-rotation fit of a pan's first pair, which the essential matrix refuses;
* ``depth_first``: disparity-only updates before the new keyframe's pose moves;
* :func:`held_updates` (``hold_centre``): during the new keyframe's first updates its camera centre
  is put back after every update, so that its rotation and depth settle before its translation is free.

They stay off: on the pan bench (``bench/track_hard.py --variants "rotation start" "rotation first"``)
the start alone is neutral and the held centre worse; a right start is pulled short again by the
later window updates (project measurement).
"""
from __future__ import annotations

import torch

from tomgs_recon.geometry.lie import so3_exp
from tomgs_recon.tracking.ba import BAOptions, motion_terms


def rotation_pose(kf_pose: torch.Tensor, kf_disp: torch.Tensor, guess: torch.Tensor, intr: torch.Tensor,
                  target: torch.Tensor, weight: torch.Tensor, opts: BAOptions, iters: int = 8) -> torch.Tensor | None:
    """World-to-camera pose of a frame whose flow from keyframe (``kf_pose``, ``kf_disp`` (h, w)) is
    ``target`` (h, w, 2) with confidences ``weight`` (h, w): Gauss-Newton on eq. (2) motion-only over
    the rotation alone (left perturbations ``exp([0, w]) T``, which keep the camera centre
    ``-R^T t``), starting from ``guess``. None when the result is not finite."""
    tgt = target.to(torch.float64)[None]
    wgt = weight.to(torch.float64)[None, ..., None].expand(1, *weight.shape, 2).contiguous()
    zero = torch.zeros(1, dtype=torch.long)
    terms = motion_terms(kf_pose[None], kf_disp[None], intr, tgt, wgt, zero, zero, 1, opts.weight_scale,
                         opts.robust_delta)
    pose = guess.to(torch.float64).clone()[None]
    for _ in range(iters):
        H, g = terms(pose)
        Hr, gr = H[0, 3:, 3:], g[0, 3:]
        Hr = Hr + torch.diag(opts.ep + opts.lm * torch.diagonal(Hr))
        L, info = torch.linalg.cholesky_ex(Hr)
        if int(info) != 0:
            return None
        w = torch.cholesky_solve(gr[:, None], L)[:, 0]
        R = so3_exp(w)
        pose[0, :3, :3] = R @ pose[0, :3, :3]
        pose[0, :3, 3] = R @ pose[0, :3, 3]
    return pose[0] if bool(torch.isfinite(pose).all()) else None


def flow_rotation(graph, guess: torch.Tensor, min_conf_fraction: float, opts: BAOptions,
                  iters: int) -> torch.Tensor:
    """``guess`` with its rotation fitted (:func:`rotation_pose`) to the flow of the operator's motion
    filter from the graph's newest keyframe; ``guess`` itself when the operator keeps no such flow,
    fewer than ``min_conf_fraction`` of its cells are confident (> 0.1) or the fit fails."""
    g = graph
    m = g.op.motion_target(g.h, g.w)
    if m is None or float((m[1] > 0.1).double().mean()) < min_conf_fraction:
        return guess
    pose = rotation_pose(g.poses[-1], g.disps[-1], guess, g.intr, m[0], m[1], opts, iters)
    return guess if pose is None else pose


def held_updates(graph, n: int, t0: int, opts: BAOptions, use_dso: bool, hold: tuple):
    """``n`` updates of the graph over poses [t0, K) -> ``(info, hold)``. ``hold`` = (updates left,
    centre): during that many updates the newest keyframe's camera centre is put back to ``centre``
    after each; the returned hold counts what is left."""
    left, c = hold
    info = None
    for _ in range(min(n, left)):
        info = graph.update(1, t0, graph.K, opts, use_dso=use_dso)
        graph.set_pose(graph.K - 1, hold_centre(graph.poses[-1], c))
    if n > left:
        info = graph.update(n - left, t0, graph.K, opts, use_dso=use_dso)
    return info, (max(0, left - n), c)


def hold_centre(pose: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``pose`` (world-to-camera) with its rotation kept and its camera centre moved to ``centre``."""
    out = pose.clone()
    out[:3, 3] = -pose[:3, :3] @ centre
    return out


def camera_centre(pose: torch.Tensor) -> torch.Tensor:
    """Camera centre ``-R^T t`` of a world-to-camera pose."""
    return -pose[:3, :3].T @ pose[:3, 3]
