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
from dataclasses import dataclass, field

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


def refinement_plan(cfg, n_inputs: int, coarse: bool, n_dropped: int = 0) -> tuple[int, int]:
    """(coarse, full-size) refinement iterations of a map of ``n_inputs`` mapping inputs under a
    :class:`~tomgs_recon.mapping.map_config.MapConfig` (no coarse part when ``coarse`` is False), less
    the share of the ``n_dropped`` redundant keyframes with ``cfg.budget_kept_views``: the budget buys
    iterations per view the refinement trains on."""
    if cfg.budget_kept_views:
        n_inputs = max(n_inputs - int(n_dropped), 1)
    n_coarse = scaled_budget(cfg.final_coarse_per_view, n_inputs, cfg.final_coarse_iterations) if coarse else 0
    return n_coarse, scaled_budget(cfg.final_per_view, n_inputs, cfg.final_iterations)


def held_in_loss(latest: np.ndarray) -> float:
    """The held-in loss: the mean over mapping views of each view's latest loss (views not rendered
    yet left out; NaN when none was). One iteration renders one view, so this is a smooth, low-noise
    estimate of the whole map's fit where one iteration's loss is mostly the choice of view."""
    v = np.asarray(latest, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def fit_weights(latest: np.ndarray, mix: float) -> np.ndarray:
    """Sampling probabilities of the refinement's views from their latest losses ``latest`` [V]:
    ``1 - mix`` spread uniformly, ``mix`` in proportion to the loss, so views that are already
    fitted get fewer iterations (views not rendered yet count as the worst one; ``mix`` <= 0 or no
    loss known yet: uniform)."""
    v = np.asarray(latest, np.float64)
    n = v.size
    uniform = np.full(n, 1.0 / max(n, 1))
    seen = np.isfinite(v)
    if mix <= 0 or n == 0 or not seen.any():
        return uniform
    v = np.where(seen, v, v[seen].max())
    v = np.maximum(v, 0.0)
    if v.sum() <= 0:
        return uniform
    m = min(float(mix), 1.0)
    p = (1.0 - m) * uniform + m * v / v.sum()
    return p / p.sum()


def keyframe_done(values: Sequence[float], n_done: int, cfg) -> bool:
    """Per-keyframe stopping: True once a new keyframe has had at least ``kf_min_iterations`` and its
    own loss (``values``: one per iteration of this keyframe, the newest view is rendered in each)
    plateaued over windows of ``kf_plateau_window`` (:func:`plateaued`, ``kf_plateau_tol``; 0 = the
    whole ``iters_per_keyframe``)."""
    if cfg.kf_plateau_tol <= 0 or n_done < cfg.kf_min_iterations:
        return False
    return plateaued(values, cfg.kf_plateau_window, cfg.kf_plateau_tol)


def epoch_window(cfg, n_views: int) -> int:
    """Iterations per window of the refinement's convergence test: ``plateau_epochs`` epochs (an epoch
    renders each of the ``n_views`` mapping views once on average), at least ``plateau_window``. One
    iteration improves mostly the one view it renders, so the held-in loss falls ~1/N as fast per
    iteration on N views: a window counted in epochs keeps the rule the same from 9 to 50+ keyframes."""
    if cfg.plateau_window <= 0:
        return 0
    return max(int(cfg.plateau_window), int(round(cfg.plateau_epochs * n_views)))


def refinement_view(rng: np.random.Generator, kept: Sequence[int], latest: np.ndarray, mix: float) -> int:
    """The view of one refinement iteration: uniform over ``kept`` when ``mix`` <= 0; else first each
    view with no loss in ``latest`` yet (one epoch), then sampled by :func:`fit_weights`."""
    if mix <= 0:
        return int(rng.choice(kept))
    latest = np.asarray(latest, np.float64)
    unseen = [k for k, v in zip(kept, latest) if not np.isfinite(v)]
    if unseen:
        return int(rng.choice(unseen))
    return int(rng.choice(kept, p=fit_weights(latest, mix)))


@dataclass
class HeldIn:
    """Each mapping input's latest map-alone L1 in the current refinement part (NaN: not rendered in
    it yet) and the held-in loss (:func:`held_in_loss` over the kept views) after each iteration,
    recorded once every kept view has a loss."""

    latest: np.ndarray
    series: list[float] = field(default_factory=list)

    def reset(self) -> None:
        self.latest[:] = np.nan
        self.series.clear()

    def record(self, view_losses: Sequence[tuple[int, float]], kept: Sequence[int]) -> None:
        for k, v in view_losses:
            self.latest[k] = v
        if np.isfinite(self.latest[list(kept)]).all():
            self.series.append(held_in_loss(self.latest[list(kept)]))

    def state(self) -> dict:
        return {"latest": self.latest.copy(), "series": list(self.series)}

    def load(self, d: dict) -> None:
        if len(d["latest"]) == len(self.latest):
            self.latest = np.asarray(d["latest"], np.float64).copy()
            self.series = [float(v) for v in d["series"]]
