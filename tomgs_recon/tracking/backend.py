"""Backend: final global bundle adjustment (+ DSO) over all keyframes (DROID-SLAM
``droid_backend.py``, docs/odometry.md §2.5).

The map is rescaled to mean disparity 1 (monocular), a new graph over all keyframes is built
from temporal edges (|i - j| <= radius) and proximity edges (frame distance < ``thresh``, added by
increasing distance with non-maximum suppression of radius ``nms``, at most ``max_factor_mult * K``
edges), and ``steps1`` then ``steps2`` updates run with the backend damping (lm 1e-5, ep 1e-2),
alternating DBA and the DSO step when priors exist.

With ``components`` (one id per keyframe position: segments the frontend could not relocalise
against each other) proximity edges stay inside a component: keyframes of unlinked components
are in unrelated gauges, and an edge chosen by their frame distance would glue them by chance.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from tomgs_recon.tracking.ba import BAOptions
from tomgs_recon.tracking.graph import FactorGraph
from tomgs_recon.tracking.projective import frame_distance


@dataclass
class BackendConfig:
    """Global BA parameters (DROID backend values, docs/odometry.md §2.5)."""

    enabled: bool = True
    """run the global BA over all keyframes after the frontend"""
    thresh: float = 22.0
    """proximity edges below this frame distance (grid px, DROID 22)"""
    radius: int = 2
    """temporal edges |i - j| <= radius (DROID 2)"""
    nms: int = 3
    """suppression radius around chosen edges (DROID 3)"""
    max_factor_mult: int = 16
    """at most 16 * K edges (DROID)"""
    beta: float = 0.3
    """frame-distance mix (DROID 0.3)"""
    reference_grid_width: int = 64
    """thresh scales by w / this (as the frontend's thresholds)"""
    steps1: int = 7
    """first round of updates (DROID 7)"""
    steps2: int = 12
    """second round (DROID 12)"""
    ba: BAOptions = field(default_factory=lambda: BAOptions(lm=1e-5, ep=1e-2))
    """solver of the global BA (DROID backend damping lm 1e-5, ep 1e-2)"""


def rescale_mean_disparity(graph: FactorGraph) -> float:
    """Scale the map so the mean disparity is 1 (monocular gauge); returns the factor applied."""
    s = float(graph.disps.mean())
    if not np.isfinite(s) or s <= 0:
        return 1.0
    graph.rescale(s)
    return s


def proximity_pairs(graph: FactorGraph, cfg: BackendConfig,
                    components: list[int] | None = None) -> list[tuple[int, int]]:
    """Temporal + proximity edge pairs (positions, i < j) for the global graph, none between
    keyframes of different ``components`` (when given)."""
    K = graph.K
    comp = np.zeros(K, np.int64) if components is None else np.asarray(components, np.int64)
    pairs = [(i, j) for i in range(K) for j in range(i + 1, min(K, i + cfg.radius + 1)) if comp[i] == comp[j]]
    if K <= cfg.radius + 1:
        return pairs
    ii, jj = torch.triu_indices(K, K, offset=cfg.radius + 1)
    d = torch.cat([frame_distance(graph.poses, graph.disps, graph.intr, ii[s:s + 256], jj[s:s + 256], cfg.beta)
                   for s in range(0, ii.numel(), 256)])
    thresh = cfg.thresh * (graph.w / cfg.reference_grid_width if cfg.reference_grid_width else 1.0)
    order = torch.argsort(d)
    sup = np.zeros((K, K), dtype=bool)
    for i, j in pairs:
        sup[max(0, i - cfg.nms):i + cfg.nms + 1, max(0, j - cfg.nms):j + cfg.nms + 1] = True
    limit = cfg.max_factor_mult * K // 2
    for o in order.tolist():
        if float(d[o]) >= thresh or len(pairs) >= limit:
            break
        i, j = int(ii[o]), int(jj[o])
        if sup[i, j] or comp[i] != comp[j]:
            continue
        pairs.append((i, j))
        sup[max(0, i - cfg.nms):i + cfg.nms + 1, max(0, j - cfg.nms):j + cfg.nms + 1] = True
    return pairs


def global_ba(graph: FactorGraph, cfg: BackendConfig, progress=None,
              components: list[int] | None = None) -> dict:
    """Run the backend on ``graph`` in place; returns figures."""
    if not cfg.enabled or graph.K < 3:
        return {"backend_edges": 0}
    rescale_mean_disparity(graph)
    pairs = proximity_pairs(graph, cfg, components)
    graph.replace_edges([(i, j) for i, j in pairs] + [(j, i) for i, j in pairs])
    use_dso = graph.prior is not None
    info = None
    for steps in (cfg.steps1, cfg.steps2):
        for _ in range(steps):
            info = graph.update(1, 1, graph.K, cfg.ba, use_dso=use_dso) or info
            if progress is not None:
                progress(1)
    return {"backend_edges": len(graph.edges),
            "backend_rms": None if info is None else round(float(info.rms_after), 4)}
