"""TIO: thermal-inertial-free odometry of the paper (§ II-A) -- ``track_sequence``.

Frontend (motion filter, keyframes, local DBA + DSO) -> loop closure (revisits,
:mod:`.loop_closure`) -> backend (global DBA + DSO) -> trajectory filler (every frame posed). The
update operator is pluggable (:mod:`.operator`): the default checkpoint-free ``flow`` operator or
the ``droid`` network. Pure arrays in, arrays out.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import torch

from tomgs_recon.errors import InputError, TrackingFailure
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.geometry.lie import se3_inv
from tomgs_recon.tracking.backend import BackendConfig, global_ba
from tomgs_recon.tracking.dso import DSOConfig
from tomgs_recon.tracking.filler import FillerConfig, fill_trajectory
from tomgs_recon.tracking.flow_operator import FlowOperator, FlowOperatorConfig, remove_static_pattern
from tomgs_recon.tracking.frame_source import FrameSource, frame_std, remove_static_pattern_lazy
from tomgs_recon.tracking.frontend import FailureConfig, Frontend, FrontendConfig
from tomgs_recon.tracking.graph import FactorGraph
from tomgs_recon.tracking.loop_closure import LoopClosureConfig, close_loops
from tomgs_recon.tracking.operator import UpdateOperator


@dataclass
class TrackerConfig:
    """Every tracker parameter, grouped by component (defaults cite DROID/GlORIE values)."""

    operator: str = "flow"
    """'flow' (default, checkpoint-free) | 'droid'"""
    weights: str | None = None
    """droid.pth for the droid operator"""
    device: str = "cpu"
    """droid operator device"""
    use_prior: bool = True
    """DSO layer when priors are given"""
    min_frame_std: float = 1.0
    """gray levels: frames flatter than this carry no information"""
    static_pattern_sigma: float = 4.0
    """px: high-pass scale of the fixed-pattern removal (0 = off)"""
    static_pattern_min_frames: int = 20
    """fewer frames: no pattern removal (median unreliable)"""
    torch_threads: int = 1
    """intra-op threads while tracking (small tensors: 1 is fastest)"""
    flow: FlowOperatorConfig = field(default_factory=FlowOperatorConfig)
    """the flow update operator (DIS flow + confidences)"""
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    """keyframe selection and the local window (DROID frontend)"""
    backend: BackendConfig = field(default_factory=BackendConfig)
    """the global BA over all keyframes (DROID backend)"""
    filler: FillerConfig = field(default_factory=FillerConfig)
    """DROID's 6 motion-only updates per chunk (12, GlORIE-SLAM's value, gives the same ATE:
    bench/RESULTS.md 'filler updates')"""
    dso: DSOConfig = field(default_factory=DSOConfig)
    """the DSO layer fusing the depth prior (eqs. 3-4)"""
    failure: FailureConfig = field(default_factory=FailureConfig)
    """when a segment is declared lost and tracking restarts"""
    loop: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    """revisits (loop_closure.py)"""


@dataclass
class TrackResult:
    """Tracking output (see docs/ARCHITECTURE.md, Tracking)."""

    T_cw: np.ndarray
    """(N, 4, 4) world-to-camera, every frame"""
    keyframes: np.ndarray
    """(K,) frame indices"""
    kf_depth: np.ndarray
    """(K, H, W) z-depth at working resolution (0 = invalid)"""
    kf_valid: np.ndarray
    """(K, H, W) bool multi-view-consistent mask"""
    figures: dict
    failures: list = field(default_factory=list)
    """[(first_frame, last_frame, reason)]"""
    # connected components (see :func:`frame_components`): 0 is the one with the most frames;
    # frames of -1 are not posed (lost between two components that could not be linked)
    kf_component: np.ndarray | None = None
    """(K,) component of each keyframe"""
    frame_component: np.ndarray | None = None
    """(N,) component of each frame, -1 = not posed"""


def make_operator(cfg: TrackerConfig) -> UpdateOperator:
    """The configured update operator."""
    if cfg.operator == "flow":
        return FlowOperator(cfg.flow)
    if cfg.operator == "droid":
        from tomgs_recon.tracking.droid_operator import DroidOperator, DroidOperatorConfig
        return DroidOperator(DroidOperatorConfig(weights=cfg.weights, device=cfg.device))
    raise InputError(f"unknown tracking operator {cfg.operator!r} (choose flow or droid)")


def grid_intrinsics(camera: PinholeCamera, operator: str = "flow") -> torch.Tensor:
    """(fx, fy, cx, cy) of the 1/8 grid: for the ``flow`` operator the resizing rule of
    geometry/camera.py with s = 1/8 (cell centred on the 8x8 block it pools); for ``droid``
    DROID's plain K/8 (:func:`droid_grid_intrinsics`, docs/odometry.md §2.3: its stride-8 encoders
    centre cell x on pixel 8x)."""
    if operator == "droid":
        from tomgs_recon.tracking.droid_operator import droid_grid_intrinsics
        return torch.tensor(droid_grid_intrinsics(camera), dtype=torch.float64)
    c = camera.scaled(1.0 / 8.0)
    return torch.tensor([c.fx, c.fy, c.cx, c.cy], dtype=torch.float64)


def pool_disparity(prior, h: int, w: int) -> np.ndarray:
    """Mean of valid (> 0) disparities in each 8x8 block: (N, H, W) -> (N, h, w); a
    :class:`FrameSource` is pooled one frame at a time."""
    if isinstance(prior, FrameSource):
        out = np.zeros((len(prior), h, w))
        for i in range(len(prior)):
            out[i] = pool_disparity(prior.frame(i)[None], h, w)[0]
        return out
    p = np.asarray(prior, dtype=np.float64)[:, : 8 * h, : 8 * w]
    p = np.where(np.isfinite(p) & (p > 0), p, 0.0)
    v = (p > 0).reshape(p.shape[0], h, 8, w, 8).sum((2, 4))
    s = p.reshape(p.shape[0], h, 8, w, 8).sum((2, 4))
    return np.where(v > 0, s / np.maximum(v, 1), 0.0)


def upsample_grid(x: np.ndarray, H: int, W: int, nearest: bool = False) -> np.ndarray:
    """(h, w) grid map -> (H, W) (pixel-centre aligned resize, borders replicated)."""
    h, w = x.shape
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    up = cv2.resize(x.astype(np.float32), (8 * w, 8 * h), interpolation=interp)
    if up.shape != (H, W):
        up = cv2.copyMakeBorder(up, 0, H - 8 * h, 0, W - 8 * w, cv2.BORDER_REPLICATE)
    return up


def _ranges(frames: list[int]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for f in sorted(frames):
        if out and f == out[-1][1] + 1:
            out[-1][1] = f
        else:
            out.append([f, f])
    return [(a, b) for a, b in out]


def frame_components(kf_frames: np.ndarray, kf_comp: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(kf_component, frame_component)`` relabelled so that 0 has the most frames.

    A frame between two keyframes of one component belongs to it (interpolated or refined
    there); a frame before the first / after the last keyframe to the nearest keyframe's; a
    frame between keyframes of different components to neither (-1): no pose of it is in a
    gauge that either side can vouch for."""
    kf_frames = np.asarray(kf_frames, np.int64)
    kf_comp = np.asarray(kf_comp, np.int64)
    order = np.argsort(kf_frames)
    kf_frames, comp_sorted = kf_frames[order], kf_comp[order]
    fc = np.full(n, -1, np.int64)
    j = np.searchsorted(kf_frames, np.arange(n), side="right")    # first keyframe after t
    for t in range(n):
        before = comp_sorted[j[t] - 1] if j[t] > 0 else None
        after = comp_sorted[j[t]] if j[t] < len(kf_frames) else None
        if j[t] > 0 and kf_frames[j[t] - 1] == t:
            fc[t] = before
        elif before is None or after is None:
            fc[t] = after if before is None else before
        elif before == after:
            fc[t] = before
    ids, counts = np.unique(fc[fc >= 0], return_counts=True)
    rank = {int(c): r for r, c in enumerate(ids[np.lexsort((ids, -counts))])}
    relabel = np.vectorize(lambda c: rank.get(int(c), -1), otypes=[np.int64])
    out_kf = np.empty(len(kf_comp), np.int64)
    out_kf[order] = relabel(comp_sorted)
    return out_kf, relabel(fc) if n else fc


def track_sequence(images_u8: np.ndarray | FrameSource, camera: PinholeCamera, timestamps, frozen=None,
                   prior: np.ndarray | None = None, mask: np.ndarray | None = None,
                   cfg: TrackerConfig | None = None, operator: UpdateOperator | None = None,
                   progress: Callable[[str, int, int], None] | None = None) -> TrackResult:
    """Track a sequence of enhanced 8-bit frames (N, H, W); see :class:`TrackResult`.

    ``images_u8`` and ``prior`` may be :class:`FrameSource` s: frames are then read when the
    tracker reaches them and only the keyframes' images stay in memory (same result as arrays).
    ``prior`` is a monocular disparity (N, H, W) enabling the DSO layer; ``mask`` (H, W) marks
    static-mask pixels to ignore (0). Raises :class:`TrackingFailure` when the sequence cannot be
    tracked (e.g. constant frames) or failed ranges exceed ``failure.max_failed_fraction``.
    """
    cfg = cfg or TrackerConfig()
    threads = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    try:
        return _track(images_u8, camera, timestamps, frozen, prior, mask, cfg, operator, progress)
    finally:
        torch.set_num_threads(threads)


def _track(images_u8, camera, timestamps, frozen, prior, mask, cfg, operator, progress) -> TrackResult:
    """Checked inputs -> frontend -> backend -> filler -> checked outcome -> keyframe depths."""
    t_start = time.perf_counter()
    images, ts, no_info = _checked_inputs(images_u8, camera, timestamps, frozen, mask, cfg)
    N, H, W = images.shape
    h, w = H // 8, W // 8
    use_prior = prior is not None and cfg.use_prior
    prior_grid = torch.from_numpy(pool_disparity(prior, h, w)) if use_prior else None

    pattern_std = 0.0
    if cfg.operator == "flow" and operator is None:
        fix = remove_static_pattern_lazy if isinstance(images, FrameSource) else remove_static_pattern
        images, pattern_std = fix(images, cfg.static_pattern_sigma, min_frames=cfg.static_pattern_min_frames)
    op = operator or make_operator(cfg)
    graph = FactorGraph(op, grid_intrinsics(camera, op.name), h, w, dso=cfg.dso, mask=mask)
    fe = _run_frontend(graph, images, no_info, prior_grid, cfg, progress)
    t_front = time.perf_counter()
    comps = fe.components()
    loops = close_loops(graph, fe.images, comps, cfg.loop, cfg.frontend.features)
    t_loop = time.perf_counter()
    back = global_ba(graph, cfg.backend, components=comps) if graph.K >= 3 else {"backend_edges": 0}
    t_back = time.perf_counter()
    T_cw, fill = fill_trajectory(graph, images, ts, no_info, cfg.filler)
    dso_steps = graph.refine_depths(cfg.dso.refine_steps, cfg.backend.ba) if use_prior and cfg.dso.depth_only else 0
    t_fill = time.perf_counter()

    kf_comp, frame_comp = frame_components(np.asarray(graph.frames), np.asarray(comps), N)
    failures, failed_frames = _checked_outcome(T_cw, fe, frame_comp, N, cfg)
    kf_depth, kf_valid, cons = _keyframe_depths(graph, H, W)
    figures = {
        "frames": int(N),
        "keyframes": int(graph.K),
        "edges": int(back.get("backend_edges") or len(graph.edges)),
        "iterations": int(graph.stats.iterations),
        "s_per_frame": round((time.perf_counter() - t_start) / N, 4),
        "frontend_s": round(t_front - t_start, 2),
        "loop_s": round(t_loop - t_front, 2),
        "backend_s": round(t_back - t_loop, 2),
        "filler_s": round(t_fill - t_back, 2),
        **_failure_figures(fe, failures, failed_frames, kf_comp, frame_comp, no_info),
        "filler_refined": fill["refined"],
        "filler_fallback": fill["fallback"],
        "dso": bool(use_prior),
        "dso_depth_steps": int(dso_steps),
        "static_pattern_std": round(pattern_std, 2),
        "operator": op.name,
        "consistent_fraction": round(float(cons.mean()) if cons.size else 0.0, 3),
        "backend_rms": back.get("backend_rms"),
        "loop_candidates": loops["loop_candidates"],
        "loops_rejected": loops["loops_rejected"],
        "loops": loops["loops"],
    }
    if hasattr(op, "flow_calls"):
        figures["flow_calls"] = int(op.flow_calls)
    return TrackResult(T_cw=T_cw.numpy(), keyframes=np.asarray(graph.frames, dtype=np.int64),
                       kf_depth=kf_depth, kf_valid=kf_valid, figures=figures, failures=failures,
                       kf_component=kf_comp,
                       frame_component=frame_comp)


def _checked_inputs(images_u8, camera: PinholeCamera, timestamps, frozen, mask,
                    cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images (N, H, W) uint8, timestamps (N,), no-information mask (N,): frozen or flat frames);
    raises :class:`InputError` on malformed input and :class:`TrackingFailure` when no frame
    carries information."""
    images = images_u8 if isinstance(images_u8, FrameSource) else np.asarray(images_u8)
    if images.ndim != 3 or images.dtype != np.uint8:
        raise InputError(f"track: expected uint8 frames (N, H, W), got {images.dtype} {images.shape}")
    N, H, W = images.shape
    if (camera.width, camera.height) != (W, H):
        raise InputError(f"track: camera is {camera.width}x{camera.height} but frames are {W}x{H}")
    h, w = H // 8, W // 8
    if h < 4 or w < 4:
        raise InputError(f"track: frames of {W}x{H} are too small (need at least 32x32)")
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.shape != (N,) or np.any(np.diff(ts) <= 0):
        raise InputError("track: timestamps must be strictly increasing, one per frame")
    frozen = np.zeros(N, bool) if frozen is None else np.asarray(frozen, bool)
    std = frame_std(images)
    flat = std < cfg.min_frame_std
    no_info = frozen | flat
    if no_info.all():
        raise TrackingFailure(f"track: frames 0-{N - 1} are all constant or frozen (max std "
                              f"{std.max():.2f} gray levels): nothing to track")
    if mask is not None and mask.shape != (H, W):
        raise InputError(f"track: mask is {mask.shape[1]}x{mask.shape[0]}, frames are {W}x{H}")
    return images, ts, no_info


def _run_frontend(graph: FactorGraph, images: np.ndarray, no_info: np.ndarray, prior_grid,
                  cfg: TrackerConfig, progress) -> Frontend:
    """Every informative frame through the frontend, then its final keyframe; raises
    :class:`TrackingFailure` when fewer than two keyframes result (no measurable motion)."""
    N = len(images)
    fe = Frontend(graph, cfg.frontend, cfg.failure)
    for t in range(N):
        if no_info[t]:
            continue
        fe.add_frame(t, images[t], None if prior_grid is None else prior_grid[t])
        if progress is not None:
            progress("frontend", t + 1, N)
    informative = np.flatnonzero(~no_info)
    fe.finish(int(informative[-1]), images[informative[-1]],
              None if prior_grid is None else prior_grid[informative[-1]])
    if graph.K < 2:
        raise TrackingFailure(f"track: no camera motion could be measured in frames 0-{N - 1} "
                              f"({graph.K} keyframe); the sequence has too little texture or motion")
    return fe


def _checked_outcome(T_cw: torch.Tensor, fe: Frontend, frame_comp: np.ndarray, N: int,
                     cfg: TrackerConfig) -> tuple[list, list[int]]:
    """The frontend's failure ranges and the frames inside them; raises :class:`TrackingFailure`
    on non-finite poses or when more than ``failure.max_failed_fraction`` of the frames are lost."""
    failures = list(fe.result.failures)
    failed_frames = sorted({f for a, b, _ in failures for f in range(a + 1, b + 1)})
    if not torch.isfinite(T_cw).all():
        raise TrackingFailure("track: the optimisation diverged (non-finite poses)")
    # frames of a lost range that a relocalisation re-linked, or that belong to a component of
    # their own, are posed: only the frames outside every component count as lost
    lost = [f for f in failed_frames if frame_comp[f] < 0]
    if len(lost) > cfg.failure.max_failed_fraction * N:
        rng = ", ".join(f"{a}-{b}" for a, b in _ranges(lost)[:5])
        raise TrackingFailure(f"track: lost tracking in {len(lost)} of {N} frames "
                              f"(frames {rng}): {failures[0][2]}")
    return failures, failed_frames


def _keyframe_depths(graph: FactorGraph, H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframe z-depths (K, H, W) upsampled from the grid disparities (0 = invalid), their
    multi-view-consistent masks (K, H, W) and the grid consistency (K, h, w)."""
    cons = graph.consistency().numpy() if graph.K >= 2 else np.zeros((graph.K, graph.h, graph.w), bool)
    disp = graph.disps.numpy()
    kf_depth = np.zeros((graph.K, H, W), np.float32)
    kf_valid = np.zeros((graph.K, H, W), bool)
    for k in range(graph.K):
        up = upsample_grid(disp[k], H, W)
        kf_depth[k] = np.where(up > 0, 1.0 / np.maximum(up, 1e-6), 0.0)
        kf_valid[k] = upsample_grid(cons[k].astype(np.float32), H, W, nearest=True) > 0.5
    return kf_depth, kf_valid, cons


def _failure_figures(fe: Frontend, failures: list, failed_frames: list[int], kf_comp: np.ndarray,
                     frame_comp: np.ndarray, no_info: np.ndarray) -> dict:
    """Losses, restarts, relocalisations and components of a run (part of ``TrackResult.figures``)."""
    return {
        "failures": len(failures),
        "failed_frames": len(failed_frames),
        "failure_ranges": [[a, b] for a, b in _ranges(failed_frames)],
        "restarts": list(fe.result.restarts),
        "two_view_starts": list(fe.result.two_view),
        "feature_seeds": list(fe.result.feature_seeds),
        "links": list(fe.result.links),
        "components": int(kf_comp.max() + 1) if len(kf_comp) else 0,
        "main_component_frames": int((frame_comp == 0).sum()),
        "unposed_frames": int((frame_comp < 0).sum()),
        "no_info_frames": int(no_info.sum()),
    }


def camera_to_world(T_cw: np.ndarray) -> np.ndarray:
    """T_wc of world-to-camera poses (N, 4, 4)."""
    return se3_inv(torch.from_numpy(np.asarray(T_cw, dtype=np.float64))).numpy()
