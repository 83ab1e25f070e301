"""Iteration budgets of the mapper and the convergence test that ends its refinement early.

The refinement (mapper step 5) spends a budget that grows with the number of mapping views, so the
time per keyframe stays flat from a 9-keyframe sample to a 50-keyframe sequence, and stops before
the budget when the map has converged: the map-alone L1 of the views it trains on (``l1_map``, the
training-view side of ``tomgs eval``'s ``psnr_ply``) averaged over a window of iterations no longer
falls by a set fraction from one window to the next. Each iteration sees one random view, so a
window of a few dozen iterations averages over most views of a small map.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def scaled_budget(per_view: float, n_views: int, cap: int) -> int:
    """``per_view`` x ``n_views`` iterations, at most ``cap`` (``per_view`` <= 0: ``cap`` itself)."""
    if per_view <= 0:
        return max(int(cap), 0)
    return int(min(max(round(per_view * max(n_views, 1)), 0), max(int(cap), 0)))


def plateaued(values: Sequence[float], window: int, rel_tol: float) -> bool:
    """True when the mean of the last ``window`` values is not below the mean of the ``window``
    before it by more than ``rel_tol`` (a fraction of the earlier mean). False while fewer than
    ``2 * window`` values exist, or when ``window`` <= 0 or ``rel_tol`` <= 0 (test off)."""
    if window <= 0 or rel_tol <= 0 or len(values) < 2 * window:
        return False
    v = np.asarray(values[-2 * window:], np.float64)
    before, last = float(v[:window].mean()), float(v[window:].mean())
    if not np.isfinite(before) or not np.isfinite(last):
        return False
    return before - last < rel_tol * abs(before)


def refinement_plan(cfg, n_inputs: int, coarse: bool) -> tuple[int, int]:
    """(coarse, full-size) refinement iterations of a map of ``n_inputs`` mapping inputs under a
    :class:`~tomgs_recon.mapping.map_config.MapConfig` (no coarse part when ``coarse`` is False)."""
    n_coarse = scaled_budget(cfg.final_coarse_per_view, n_inputs, cfg.final_coarse_iterations) if coarse else 0
    return n_coarse, scaled_budget(cfg.final_per_view, n_inputs, cfg.final_iterations)
