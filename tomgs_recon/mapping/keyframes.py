"""MonoGS-style keyframe selection and window for the mapper, and the scene scale.

:func:`is_new_keyframe` (MonoGS ``is_keyframe``) and :func:`update_window` (``add_to_window``) work
on occlusion-aware visibility masks of the Gaussians (bool tensors over the map); the thresholds
come from :class:`~tomgs_recon.mapping.mapper.MapConfig` (docs/splatting.md §5.2).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:  # pragma: no cover
    from tomgs_recon.mapping.mapper import MapConfig


def iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """Intersection over union of two bool visibility masks."""
    u = int((a | b).sum())
    return float((a & b).sum()) / u if u else 0.0


def overlap_coefficient(a: torch.Tensor, b: torch.Tensor) -> float:
    """|A∩B| / min(|A|, |B|) (MonoGS ``add_to_window``)."""
    m = min(int(a.sum()), int(b.sum()))
    return float((a & b).sum()) / m if m else 0.0


def is_new_keyframe(dist: float, median_depth: float, overlap_iou: float, cfg: MapConfig) -> bool:
    """MonoGS ``is_keyframe``: far enough, or little overlap and not too close."""
    far = dist > cfg.kf_translation * median_depth
    moved = dist > cfg.kf_min_translation * median_depth
    return bool(far or (overlap_iou < cfg.kf_overlap and moved))


def update_window(window: list[int], new: int, vis: dict[int, torch.Tensor], centres: np.ndarray,
                  cfg: MapConfig) -> tuple[list[int], list[int]]:
    """MonoGS ``add_to_window``: returns (new window newest-first, removed keyframes).

    The 2 newest are never removed; the oldest keyframe whose overlap coefficient with the new one
    is ≤ ``kf_cutoff`` is dropped; if the window is still too long, the keyframe maximising
    sqrt(d(i, new))·Σ_j 1/d(i, j) (DSO) is dropped.
    """
    win = [new] + [k for k in window if k != new]
    removed: list[int] = []
    keep_n = 2
    cut = [k for k in win[keep_n:] if overlap_coefficient(vis[new], vis[k]) <= cfg.kf_cutoff]
    if cut:
        win.remove(cut[-1])
        removed.append(cut[-1])
    if len(win) > cfg.window_size:
        cand = win[keep_n:]
        c = centres[cand]
        d_new = np.linalg.norm(c - centres[new], axis=1) + 1e-9
        dij = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(cand)) * 1e30 + 1e-9
        score = np.sqrt(d_new) * (1.0 / dij).sum(axis=1)
        drop = cand[int(np.argmax(score))]
        win.remove(drop)
        removed.append(drop)
    return win, removed


def scene_extent(T_cw: np.ndarray, depth: np.ndarray, valid: np.ndarray) -> float:
    """Scene scale for thresholds: max(1.1 × camera-centre radius (graphdeco), median depth)."""
    d = depth[valid & (depth > 0)]
    return extent_from_median(T_cw, float(np.median(d)) if d.size else None)


def extent_from_median(T_cw: np.ndarray, median_depth: float | None) -> float:
    """:func:`scene_extent` from the pooled median depth (None: no valid depth), which a caller
    streaming over its views computes without holding them all."""
    R = T_cw[:, :3, :3]
    c = -np.einsum("kji,kj->ki", R, T_cw[:, :3, 3])
    radius = float(np.linalg.norm(c - c.mean(0), axis=1).max()) * 1.1 if len(c) else 0.0
    med = 1.0 if median_depth is None else float(median_depth)
    return max(radius, med, 1e-6)


def support_frames(keyframes, n_frames: int, max_gap: int, exclude=()) -> list[int]:
    """Frames to add to sorted tracker ``keyframes`` so that consecutive mapping views are at most
    ``max_gap`` frames apart: evenly spaced inside each longer gap, and up to the last frame after
    the last keyframe (0 = none). Frames in ``exclude`` (lost or frozen) are skipped.
    Project addition: the tracker's keyframes can be 40+ frames apart where the camera moves
    slowly, and the frames' own tone mapping drifts over such gaps (mapping/appearance.py)."""
    if max_gap <= 0 or not len(keyframes):
        return []
    kfs = sorted(int(k) for k in keyframes)
    spans = list(zip(kfs[:-1], kfs[1:]))
    if kfs[-1] < n_frames - 1:
        spans.append((kfs[-1], n_frames - 1))
    skip = set(int(e) for e in exclude) | set(kfs)
    out: set[int] = set()
    for a, b in spans:
        tail = b not in kfs                       # the end of the sequence needs a view itself
        m = -(-(b - a) // max_gap) - (0 if tail else 1)
        for j in range(1, m + 1):
            f = a + int(round(j * (b - a) / (m + (0 if tail else 1))))
            if f not in skip:
                out.add(f)
    return sorted(out)
