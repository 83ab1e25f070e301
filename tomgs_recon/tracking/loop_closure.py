"""Loop closure for revisits: appearance retrieval over keyframes, geometric verification, a
Sim(3) pose-graph correction, then long-range dense edges for the global BA.

The frontend only links keyframes inside its window (and the backend those its drifted poses
already put close together), so a camera that comes back to a place keeps the drift it collected
on the way. After the frontend, before the backend:

1. **Retrieval** (:func:`global_descriptor`, :func:`loop_candidates`): one descriptor per
   keyframe, a small blurred thumbnail of the tracker's own image, zero mean and unit norm; two
   keyframes are compared by the dot product (normalised cross-correlation). The tracking image
   is already normalised locally (gain, offset and hot objects do not change it), so the
   thumbnail keeps the layout of the scene's texture, costs ~0.1 ms per keyframe and needs no
   vocabulary (an ORB bag of words would have to be trained on the sequence itself); it only
   ranks candidates, verification decides. Candidates are earlier keyframes of the same
   component at least ``min_keyframe_gap`` keyframes and ``min_frame_gap`` frames back that share
   no edge with the query yet (so no pair the frontend window already holds).
2. **Verification** (:func:`verify_pair`): ORB matches of the two keyframes, the earlier one's
   lifted to 3-D with its depths, PnP RANSAC (:func:`features.locate`), the similarity between
   the two keyframes' depth gauges (:func:`features.sim3_between`: depth ratio, Umeyama's scale,
   point gap). Accepted only with ``min_inliers`` inliers and a pose that differs from the
   tracked relative pose by no more than drift can explain (``max_rotation_deg``,
   ``max_drift`` of the path travelled between the two).
3. **Correction** (:func:`pose_graph`, :func:`correct_poses`): a dense edge is linearised at
   the current poses, its flow searched from the current reprojection, and one edge across a
   drifted loop would have to pull the whole drift back through the BA against every temporal
   edge. So the keyframes are first moved by a Sim(3) pose graph (as ORB-SLAM's essential
   graph): the tracked relative poses of neighbouring keyframes as odometry edges, the verified
   loops as heavier loop edges (scipy's sparse least squares), a loop that disagrees with the
   others dropped (leave-one-out). Each keyframe's pose and disparity take its similarity.
4. **Dense edges**: every kept loop becomes an edge pair of the factor graph; the global BA
   (backend.py, which re-estimates every edge held) then runs across them with the flow
   operator's correlation and confidence as for any other edge, and its proximity edges
   (frame distance) now also find the revisited keyframes that the correction brought close.

:func:`close_loops` runs 1-4 on a :class:`FactorGraph` in memory (no file access).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from tomgs_recon.geometry.lie import se3_inv
from tomgs_recon.tracking import features as ft
from tomgs_recon.tracking.graph import FactorGraph


@dataclass
class LoopClosureConfig:
    """Loop-closure parameters (project values; bench/RESULTS.md "Loop closure")."""

    enabled: bool = True
    """loop closure on revisits (off: the trajectory without it)"""
    thumb_width: int = 32
    """retrieval thumbnail width in px (height by the aspect ratio)"""
    thumb_blur: float = 0.5
    """Gaussian blur before shrinking, in thumbnail px (small shifts)"""
    min_keyframe_gap: int = 3
    """candidates at least this many keyframes earlier"""
    min_frame_gap: int = 30
    """... and this many frames earlier"""
    candidates: int = 3
    """best-ranked earlier keyframes verified per keyframe"""
    min_similarity: float = 0.6
    """thumbnail correlation below this: not a candidate"""
    min_inliers: int = 40
    """PnP inliers to accept a loop"""
    min_inlier_ratio: float = 0.3
    """PnP inliers / lifted matches to accept a loop"""
    max_rotation_deg: float = 20.0
    """verified vs tracked relative rotation: more is not drift"""
    max_drift: float = 0.5
    """verified vs tracked relative position, over the path between them"""
    min_drift_abs: float = 0.05
    """... plus this many mean keyframe steps"""
    odometry_span: int = 2
    """pose graph: odometry edges between keyframes up to this many apart"""
    sigma_rotation_deg: float = 0.5
    """pose graph: error scale of an edge's rotation"""
    sigma_translation_step: float = 0.05
    """... of its translation, in mean keyframe steps"""
    sigma_log_scale: float = 0.01
    """... of its log scale"""
    loop_weight: float = 10.0
    """pose graph: a loop edge's weight over an odometry edge's (one verified view against the many small
    errors of a chain)"""
    max_residual_deg: float = 3.0
    """a loop whose rotation differs from the others' prediction by more is dropped"""
    max_residual_step: float = 2.0
    """... or whose position does by more than this many keyframe steps"""
    max_loops: int = 8
    """loops kept for the pose graph (most PnP inliers first)"""
    pose_graph_iters: int = 100
    """least-squares function evaluations of the pose graph"""


# --- retrieval -------------------------------------------------------------------------------
def global_descriptor(image: np.ndarray, cfg: LoopClosureConfig) -> np.ndarray:
    """Zero-mean unit-norm blurred thumbnail (flattened float32) of a tracking image."""
    H, W = image.shape
    w = max(4, int(cfg.thumb_width))
    h = max(3, int(round(w * H / W)))
    f = np.asarray(image, np.float32)
    if cfg.thumb_blur > 0:
        f = cv2.GaussianBlur(f, (0, 0), cfg.thumb_blur * W / w)
    t = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA).ravel()
    t = t - t.mean()
    n = float(np.linalg.norm(t))
    return t / n if n > 0 else t


def loop_candidates(desc: np.ndarray, frames: np.ndarray, components: np.ndarray,
                    connected: set[tuple[int, int]], cfg: LoopClosureConfig) -> list[tuple[int, int, float]]:
    """``(i, j, similarity)`` with i < j keyframe positions, for each query j its at most
    ``candidates`` most similar earlier keyframes that qualify (module docstring), best first.

    ``desc`` (K, D) descriptors, ``frames`` (K,) frame indices, ``components`` (K,) component
    ids, ``connected`` the position pairs (i, j) that share an edge already."""
    K = len(desc)
    sim = desc @ desc.T
    out = []
    for j in range(K):
        ok = [i for i in range(j - cfg.min_keyframe_gap + 1)
              if frames[j] - frames[i] >= cfg.min_frame_gap and components[i] == components[j]
              and (i, j) not in connected and sim[i, j] >= cfg.min_similarity]
        ok.sort(key=lambda i: -sim[i, j])
        out += [(i, j, float(sim[i, j])) for i in ok[:cfg.candidates]]
    return out


# --- verification ----------------------------------------------------------------------------
def _sim(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = t
    return S


def _split(S: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    return s, S[:3, :3] / s, S[:3, 3]


def verify_pair(feat_i: ft.Features, disp_i: np.ndarray, feat_j: ft.Features, disp_j: np.ndarray,
                K: np.ndarray, T_ji_tracked: np.ndarray, path: float, step: float,
                fcfg: ft.FeatureConfig, cfg: LoopClosureConfig) -> tuple[np.ndarray, dict] | None:
    """``(M_ij, info)``: the verified similarity taking keyframe i's camera coordinates to keyframe
    j's (j's depth units), or None when the pair fails verification.

    ``disp_i``/``disp_j`` are the 1/8-grid disparities, ``K`` the pixel intrinsics,
    ``T_ji_tracked`` the tracked relative pose (i-camera to j-camera), ``path`` the camera path
    length between the two in the tracked gauge and ``step`` the mean keyframe step (both for
    the drift bound)."""
    X_i, ok_i = ft.lift(feat_i.pts, disp_i, K)
    vcfg = replace(fcfg, link_min_inliers=cfg.min_inliers, link_min_inlier_ratio=cfg.min_inlier_ratio)
    r = ft.locate(feat_i, X_i, ok_i, feat_j, K, vcfg)
    if r is None:
        return None
    T_ji, ia, ib, inl = r
    X_j, ok_j = ft.lift(feat_j.pts[ib[inl]], disp_j, K)
    sim = ft.sim3_between(X_i[ia[inl]][ok_j], X_j[ok_j], T_ji, np.eye(4), vcfg)
    if sim is None:
        return None
    s, R, t = sim                          # X_i = s R X_j + t
    M_ij = _inv(_sim(s, R, t)[None])[0]
    # the verified pose against the tracked one: their difference is the drift the loop corrects
    dR = T_ji[:3, :3] @ T_ji_tracked[:3, :3].T
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    c_ver = -T_ji[:3, :3].T @ T_ji[:3, 3]              # j's centre in i's camera (i's units)
    c_trk = -T_ji_tracked[:3, :3].T @ T_ji_tracked[:3, 3]
    gap = float(np.linalg.norm(c_ver - c_trk))
    info = {"inliers": int(inl.sum()), "matches": int(len(ia)), "scale": round(1.0 / s, 4),
            "rotation_deg": round(rot, 2), "position_gap": round(gap, 4)}
    if rot > cfg.max_rotation_deg or gap > cfg.max_drift * path + cfg.min_drift_abs * step:
        return None
    return M_ij, info


# --- pose graph ------------------------------------------------------------------------------
def _sims(x: np.ndarray) -> np.ndarray:
    """Similarities (n, 4, 4) of parameters (n, 7): rotation vector, translation, log scale."""
    S = np.zeros((len(x), 4, 4))
    S[:, :3, :3] = np.exp(x[:, 6])[:, None, None] * Rotation.from_rotvec(x[:, :3]).as_matrix()
    S[:, :3, 3] = x[:, 3:6]
    S[:, 3, 3] = 1.0
    return S


def _params(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_sims` (n, 4, 4) -> (n, 7)."""
    s = np.cbrt(np.linalg.det(S[:, :3, :3]))
    R = S[:, :3, :3] / s[:, None, None]
    return np.c_[Rotation.from_matrix(R).as_rotvec(), S[:, :3, 3], np.log(s)]


def _inv(S: np.ndarray) -> np.ndarray:
    """Inverses of similarities (n, 4, 4)."""
    sR = S[:, :3, :3]
    Ri = np.swapaxes(sR, 1, 2) / (sR[:, :, 0] ** 2).sum(1)[:, None, None]
    out = np.zeros_like(S)
    out[:, :3, :3] = Ri
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Ri, S[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def edge_errors(M: np.ndarray, Sa: np.ndarray, Sb: np.ndarray) -> np.ndarray:
    """(E, 7) parameters of M^-1 Sb Sa^-1 per edge (rotation vector, translation, log scale):
    zeros where the measured transform M (a's camera to b's) holds."""
    return _params(_inv(M) @ Sb @ _inv(Sa))


def pose_graph(S0: np.ndarray, edges: list[tuple[int, int, np.ndarray]], fixed: set[int],
               sigmas: tuple[float, float, float], iters: int = 100,
               weights: np.ndarray | None = None) -> np.ndarray:
    """Sim(3) world-to-camera transforms (K, 4, 4) minimising the edge errors (scipy's sparse
    trust-region least squares).

    ``S0`` (K, 4, 4) the start (keyframes in ``fixed`` stay there: the gauge), ``edges``
    ``(a, b, M_ab)`` with M_ab the measured transform from a's camera to b's, ``sigmas`` the
    scales of the rotation (rad), translation and log-scale errors, ``weights`` (E,) an extra
    factor per edge (default 1)."""
    K = len(S0)
    free = np.array([k for k in range(K) if k not in fixed], np.int64)
    if not len(free) or not edges:
        return S0.copy()
    col = np.full(K, -1, np.int64)
    col[free] = np.arange(len(free))
    w = 1.0 / np.repeat(np.asarray(sigmas, float), [3, 3, 1])
    w = w[None] * (np.ones(len(edges)) if weights is None else np.asarray(weights, float))[:, None]
    A = np.array([a for a, _, _ in edges])
    B = np.array([b for _, b, _ in edges])
    M = np.stack([m for _, _, m in edges])

    def nodes(x):
        S = S0.copy()
        S[free] = _sims(x.reshape(-1, 7))
        return S

    def fun(x):
        S = nodes(x)
        return (w * edge_errors(M, S[A], S[B])).ravel()

    jac = lil_matrix((7 * len(edges), 7 * len(free)), dtype=np.int8)
    for e, (a, b, _) in enumerate(edges):
        for k in (a, b):
            if col[k] >= 0:
                jac[7 * e:7 * e + 7, 7 * col[k]:7 * col[k] + 7] = 1
    sol = least_squares(fun, _params(S0[free]).ravel(), jac_sparsity=jac, method="trf", max_nfev=iters)
    return nodes(sol.x)


def correct_poses(T: np.ndarray, comp: np.ndarray, loops: list[tuple[int, int, np.ndarray]],
                  step: float, cfg: LoopClosureConfig) -> tuple[np.ndarray, list[int]]:
    """Pose-graph correction of the keyframe poses ``T`` (K, 4, 4) by ``loops`` [(i, j, M_ij)]:
    odometry edges between keyframes up to ``odometry_span`` apart (their tracked relative
    poses), the loops weighted ``loop_weight``, one fixed keyframe per component with loops (its
    first), keyframes of the other components fixed.

    With two loops or more, each is checked against the graph of the others: its measured
    transform is compared with the one that graph predicts (leave-one-out), and the loop that
    disagrees most, by more than ``max_residual_deg`` or ``max_residual_step`` keyframe steps, is
    dropped; repeated until the rest agree. (A heavily weighted loop is always satisfied by the
    solve itself, so its own residual would say nothing.) Returns the similarities (K, 4, 4) and
    the indices of the kept loops."""
    K = len(T)
    odo = [(a, b, T[b] @ np.linalg.inv(T[a])) for a in range(K)
           for b in range(a + 1, min(K, a + cfg.odometry_span + 1)) if comp[a] == comp[b]]
    sigmas = (np.radians(cfg.sigma_rotation_deg), cfg.sigma_translation_step * max(step, 1e-9), cfg.sigma_log_scale)

    def solve(use: list[int]) -> np.ndarray:
        cs = {int(comp[loops[n][0]]) for n in use}
        fixed = {k for k in range(K) if int(comp[k]) not in cs}
        fixed |= {int(np.flatnonzero(comp == c)[0]) for c in cs}
        wts = np.r_[np.ones(len(odo)), np.full(len(use), cfg.loop_weight)]
        return pose_graph(T, odo + [loops[n] for n in use], fixed, sigmas, cfg.pose_graph_iters, wts)

    def disagreement(n: int, S: np.ndarray) -> float:
        i, j, M = loops[n]
        e = edge_errors(M[None], S[[i]], S[[j]])[0]
        return max(np.degrees(np.linalg.norm(e[:3])) / cfg.max_residual_deg,
                   np.linalg.norm(e[3:6]) / (cfg.max_residual_step * max(step, 1e-9)))

    kept = list(range(len(loops)))
    while len(kept) >= 2:
        over = [disagreement(n, solve([m for m in kept if m != n])) for n in kept]
        if max(over) <= 1.0:
            break
        kept.pop(int(np.argmax(over)))
    return (solve(kept) if kept else T.copy()), kept


# --- the driver on a factor graph --------------------------------------------------------------
def close_loops(graph: FactorGraph, images: dict[int, np.ndarray], components: list[int],
                cfg: LoopClosureConfig, fcfg: ft.FeatureConfig,
                extra_candidates: list[tuple[int, int]] | None = None) -> dict:
    """Find, verify and close loops on ``graph`` in place (module docstring); returns figures.

    ``images``: slot -> the keyframe's tracking image; ``components`` one id per keyframe
    position (loops stay inside a component); ``extra_candidates`` position pairs verified in
    addition to the retrieved ones."""
    figures = {"loop_candidates": 0, "loops_rejected": 0, "loops": []}
    K = graph.K
    if not cfg.enabled or K < cfg.min_keyframe_gap + 1:
        return figures
    frames = np.asarray(graph.frames)
    comp = np.asarray(components)
    # a keyframe without its image (none kept) has a zero descriptor: never a candidate
    desc = [global_descriptor(images[s], cfg) if s in images else None for s in graph.slots]
    size = next((len(d) for d in desc if d is not None), 0)
    desc = np.stack([np.zeros(size, np.float32) if d is None else d for d in desc])
    idx = {s: k for k, s in enumerate(graph.slots)}
    connected = set()
    for a, b in list(graph.edges) + list(graph.inactive):
        if a in idx and b in idx:
            connected.add((min(idx[a], idx[b]), max(idx[a], idx[b])))
    cands = loop_candidates(desc, frames, comp, connected, cfg)
    cands = [(i, j) for i, j, _ in cands] + [tuple(sorted(p)) for p in (extra_candidates or [])]
    figures["loop_candidates"] = len(cands)
    if not cands:
        return figures

    K_px = ft.grid_to_pixel_intrinsics(graph.intr.tolist())
    T = graph.poses.numpy()
    disps = graph.disps.numpy()
    centres = se3_inv(graph.poses).numpy()[:, :3, 3]
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    step = float(np.mean(steps)) if len(steps) else 0.0
    feats: dict[int, ft.Features] = {}

    def feat(k):
        if k not in feats:
            feats[k] = ft.detect(images[graph.slots[k]], fcfg, graph.mask)
        return feats[k]

    best: dict[int, tuple[int, np.ndarray, dict]] = {}     # query j -> (i, M_ij, info)
    for i, j in dict.fromkeys(cands):
        path = float(steps[i:j].sum())
        r = verify_pair(feat(i), disps[i], feat(j), disps[j], K_px, T[j] @ np.linalg.inv(T[i]),
                        path, step, fcfg, cfg)
        if r is not None and (j not in best or r[1]["inliers"] > best[j][2]["inliers"]):
            best[j] = (i, r[0], r[1])
    if not best:
        return figures
    found = sorted(((i, j, M, info) for j, (i, M, info) in best.items()), key=lambda x: -x[3]["inliers"])
    found = sorted(found[:cfg.max_loops], key=lambda x: x[1])
    S_new, kept = correct_poses(T, comp, [(i, j, M) for i, j, M, _ in found], step, cfg)
    figures["loops_rejected"] = len(found) - len(kept)
    if not kept:
        return figures
    kept = [found[n] for n in kept]
    # each keyframe under its similarity: pose R, t / s and disparity * s (depth / s)
    poses = torch.empty_like(graph.poses)
    scale = torch.empty(K, dtype=graph.disps.dtype)
    for k in range(K):
        s, R, t = _split(S_new[k])
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = R, t / s
        poses[k] = torch.from_numpy(P)
        scale[k] = s
    graph.place_keyframes(poses, scale)
    graph.add_edges([(i, j) for i, j, _, _ in kept] + [(j, i) for i, j, _, _ in kept])
    figures["loops"] = [{"frame": int(frames[j]), "to_frame": int(frames[i]), **info}
                        for i, j, _, info in kept]
    return figures
