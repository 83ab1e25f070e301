"""AbsGS densification and pruning, observation-count pruning, Gaussian cap, Adam-state surgery.

AbsGS (TY424/AbsGS ``densify_and_prune``; docs/splatting.md §5.1):

* per rendered view, for every visible Gaussian (radius > 0) accumulate the norm of its signed
  2-D-mean gradient and the norm of its *absolute* (homodirectional) gradient, both converted from
  pixels to NDC units by multiplying the x/y components by (W/2, H/2) (gsplat ``_update_state``
  convention, so thresholds match across backends); count the views;
* **clone** Gaussians with mean signed grad ≥ 0.0002 whose largest scale ≤ percent_dense·extent;
* **split** (into 2, samples from the Gaussian, scales / 1.6, parent removed) Gaussians with mean
  abs grad ≥ 0.0004 whose largest scale > percent_dense·extent;
* **prune** opacity < 0.05 (the project's choice between AbsGS's 0.005 and MonoGS's 0.7 at densify time) and oversized
  Gaussians: screen radius > 20 px or world scale > 0.1·extent (AbsGS/MonoGS).

MonoGS observation-count prune: Gaussians created by the newest keyframes of the window that fewer
than 3 window keyframes observe are removed.

The strategy follows gsplat's ``Strategy`` protocol: the caller owns the parameters (``params``,
name -> tensor), the optimisers (name -> Adam) and the statistics (``state`` from
:meth:`AbsGSStrategy.initialize_state`), and calls :meth:`~AbsGSStrategy.step_pre_backward` /
:meth:`~AbsGSStrategy.step_post_backward` around each backward pass; the row surgery on tensors and
Adam moments is the free functions of :mod:`.strategy_ops`. The project's extra operations
(spawned Gaussians, observation-count prune, opacity prune) are separate methods on the same
arguments. :func:`model_params` / :func:`apply_params` convert a :class:`GaussianModel` to and from
``params`` (``kf_id`` rides along as a row tensor no optimiser holds).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from tomgs_recon.errors import InputError
from tomgs_recon.mapping.gaussians import PARAM_NAMES, GaussianModel
from tomgs_recon.mapping.strategy_ops import (Optimizers, Params, append_rows, duplicate_rows, remove_rows,
                                               split_rows)


@dataclass
class StrategyConfig:
    """AbsGS / MonoGS densification and pruning parameters."""

    grad_threshold: float = 0.0002
    """clone: mean signed 2-D grad (NDC) (AbsGS densify_grad_threshold)"""
    absgrad_threshold: float = 0.0004
    """split: mean abs 2-D grad (NDC) (AbsGS densify_grad_abs_threshold)"""
    percent_dense: float = 0.01
    """clone/split boundary × extent (3DGS/MonoGS 0.01; AbsGS 0.001)"""
    min_opacity: float = 0.05
    """prune below (project value; AbsGS 0.005, MonoGS 0.7)"""
    max_screen_radius: float = 20.0
    """prune if max 2-D radius > 20 px (AbsGS/MonoGS size_threshold)"""
    max_world_scale: float = 0.1
    """prune if max scale > 0.1 × extent (AbsGS/MonoGS)"""
    split_n: int = 2
    """AbsGS N=2"""
    split_scale_div: float = 1.6
    """0.8·N (3DGS)"""
    min_observations: int = 3
    """MonoGS: remove if fewer than 3 window keyframes observe it"""
    newest_keyframes: int = 3
    """... and it was created by one of the 3 newest keyframes"""
    max_gaussians: int = 300_000
    """hard cap (bounded memory; MonoGS #7/#31, gsplat #488)"""


STRATEGIES = ("tomgs", "gsplat-default", "gsplat-mcmc")
"""``MapConfig.densification`` values: this module's AbsGS/MonoGS strategy, or gsplat's own
``DefaultStrategy`` / ``MCMCStrategy`` (:mod:`.strategy_gsplat`)"""


def make_strategy(kind: str, cfg: StrategyConfig, refine_every: int, refine_start: int,
                  generator: torch.Generator | None = None, device: torch.device | str = "cpu"):
    """The mapper's densification strategy for ``kind`` (one of :data:`STRATEGIES`)."""
    if kind not in STRATEGIES:
        raise InputError(f"--strategy {kind}: choose {', '.join(STRATEGIES)}")
    if kind == "tomgs":
        return AbsGSStrategy(cfg, refine_every, refine_start, generator)
    from tomgs_recon.mapping.strategy_gsplat import GsplatStrategy, gsplat_strategy
    return GsplatStrategy(gsplat_strategy(kind, cfg, refine_every, refine_start), cfg, generator, device,
                          refine_every)


def make_optimizer(model: GaussianModel, lrs: dict[str, float]) -> torch.optim.Adam:
    """Adam with one parameter group per tensor (named like the model field), eps 1e-15 (MonoGS)."""
    groups = []
    for k in PARAM_NAMES:
        t = getattr(model, k).detach().clone().requires_grad_(True)
        setattr(model, k, t)
        groups.append({"params": [t], "lr": float(lrs[k]), "name": k})
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


def model_params(model: GaussianModel) -> Params:
    """``params`` view of ``model``: its parameter tensors plus ``kf_id`` (same tensor objects)."""
    return {**model.params(), "kf_id": model.kf_id}


def apply_params(model: GaussianModel, params: Params) -> None:
    """Point ``model`` at the (edited) tensors of ``params``."""
    model.set_params(params, params["kf_id"])


def model_optimizers(opt: torch.optim.Adam | None) -> Optimizers:
    """``optimizers`` for a :func:`make_optimizer` Adam (one group per parameter name)."""
    return {} if opt is None else {k: opt for k in PARAM_NAMES}


_STATS = ("grad_accum", "absgrad_accum", "count", "max_radii")


def _views(x) -> list:
    """Per-camera list from one view's tensor, a [C, ...] batch or a sequence of views."""
    if isinstance(x, torch.Tensor):
        return [x]
    return list(x)


class AbsGSStrategy:
    """AbsGS densification on gsplat's ``Strategy`` protocol (see module docstring).

    ``state`` statistics, masks and ``kf_id`` are kept on the CPU; parameters and Adam moments may
    live on any device (CUDA with the gsplat backend). Refinement runs in
    :meth:`step_post_backward` at ``step >= refine_start`` with ``(step + 1) % refine_every == 0``
    unless ``info["refine_allowed"]`` is false; ``generator`` draws the split samples and the
    subset kept at the Gaussian cap.
    """

    def __init__(self, cfg: StrategyConfig | None = None, refine_every: int = 0, refine_start: int = 0,
                 generator: torch.Generator | None = None):
        self.cfg = cfg or StrategyConfig()
        self.refine_every = int(refine_every)
        self.refine_start = int(refine_start)
        self.generator = generator

    # --- protocol -----------------------------------------------------------------------
    def initialize_state(self, scene_scale: float = 1.0) -> dict:
        """Fresh statistics (rows follow every edit), cap flag, messages and the scene extent."""
        return {**{k: torch.zeros(0) for k in _STATS}, "cap_hit": False, "messages": [],
                "scene_scale": float(scene_scale)}

    def check_sanity(self, params: Params, optimizers: Optimizers) -> None:
        missing = [k for k in PARAM_NAMES if k not in params or k not in optimizers]
        if missing:
            raise ValueError(f"AbsGSStrategy needs params and optimizers for {missing}")

    def step_pre_backward(self, params: Params, optimizers: Optimizers, state: dict, step: int,
                          info: dict) -> None:
        """Keep the gradient of the projected means (``info["means2d"]``, one tensor per view)."""
        for m in _views(info["means2d"]):
            if m.requires_grad and not m.is_leaf:
                m.retain_grad()

    def step_post_backward(self, params: Params, optimizers: Optimizers, state: dict, step: int,
                           info: dict) -> dict | None:
        """Accumulate the views' statistics, then densify + prune when ``step`` is a refine step.

        ``info``: ``means2d`` (after backward, ``.grad`` in pixels), ``absgrad`` and ``radii`` per
        view (a tensor for one view or a sequence), ``width`` and ``height`` of the render.
        Returns the refinement's counts (None when it did not refine).
        """
        for m, a, r in zip(_views(info["means2d"]), _views(info["absgrad"]), _views(info["radii"])):
            g = m.grad if m.grad is not None else torch.zeros_like(m)
            self.accumulate(state, g, a, r, info["width"], info["height"])
        every = self.refine_every
        if not info.get("refine_allowed", True) or every <= 0 or step < self.refine_start or (step + 1) % every:
            return None
        return self.densify_and_prune(params, optimizers, state)

    # --- statistics ---------------------------------------------------------------------
    @staticmethod
    def reset_stats(state: dict, n: int) -> None:
        for k in _STATS:
            state[k] = torch.zeros(n)

    def _ensure(self, state: dict, n: int) -> None:
        if any(state[k].numel() != n for k in _STATS):
            self.reset_stats(state, n)

    def accumulate(self, state: dict, means2d_grad: torch.Tensor, absgrad: torch.Tensor, radii: torch.Tensor,
                   width: int, height: int) -> None:
        """Add one view's gradients (pixel units, [N,2]) for the visible Gaussians (radii > 0)."""
        n = radii.shape[0]
        self._ensure(state, n)
        radii = radii.detach().cpu()
        vis = radii.reshape(n, -1).amax(dim=1) > 0
        ndc = torch.tensor([width / 2.0, height / 2.0])
        g = (means2d_grad.detach().float().cpu() * ndc).norm(dim=-1)
        a = (absgrad.detach().float().cpu() * ndc).norm(dim=-1)
        state["grad_accum"] += torch.where(vis, g, torch.zeros_like(g))
        state["absgrad_accum"] += torch.where(vis, a, torch.zeros_like(a))
        state["count"] += vis.float()
        r = radii.reshape(n, -1).amax(dim=1).float()
        state["max_radii"] = torch.maximum(state["max_radii"], torch.where(vis, r, torch.zeros_like(r)))

    # --- cap ----------------------------------------------------------------------------
    def room(self, params: Params) -> int:
        return max(0, self.cfg.max_gaussians - int(params["means"].shape[0]))

    def _note_cap(self, state: dict, wanted: int, allowed: int) -> None:
        if wanted > allowed:
            if not state["cap_hit"]:
                state["messages"].append(
                    f"Gaussian cap reached ({self.cfg.max_gaussians}): {wanted - allowed} new Gaussians dropped; "
                    f"further growth is limited (raise --max-gaussians to allow more)")
            state["cap_hit"] = True

    # --- AbsGS --------------------------------------------------------------------------
    def densify_and_prune(self, params: Params, optimizers: Optimizers, state: dict) -> dict[str, int]:
        """One AbsGS densify + prune step from the accumulated statistics (then reset them)."""
        cfg = self.cfg
        extent = state["scene_scale"]
        n = int(params["means"].shape[0])
        self._ensure(state, n)
        count = state["count"]
        denom = count.clamp(min=1)
        mean_g = torch.where(count > 0, state["grad_accum"] / denom, torch.zeros_like(denom))
        mean_a = torch.where(count > 0, state["absgrad_accum"] / denom, torch.zeros_like(denom))
        with torch.no_grad():
            max_scale = torch.exp(params["log_scales"]).amax(dim=1).cpu()
        small = max_scale <= cfg.percent_dense * extent
        clone = small & (mean_g >= cfg.grad_threshold)
        split = (~small) & (mean_a >= cfg.absgrad_threshold)
        # cap: prioritise the largest gradients
        budget = self.room(params)
        want = int(clone.sum()) + int(split.sum()) * (cfg.split_n - 1)
        if want > budget:
            self._note_cap(state, want, budget)
            score = torch.where(clone, mean_g / cfg.grad_threshold,
                                torch.where(split, mean_a / cfg.absgrad_threshold, torch.zeros_like(mean_g)))
            cost = torch.where(split, float(cfg.split_n - 1), 1.0) * (clone | split).float()
            order = torch.argsort(score, descending=True)
            cum = torch.cumsum(cost[order], 0)
            chosen = torch.zeros(n, dtype=torch.bool)
            chosen[order[cum <= budget]] = True
            clone &= chosen
            split &= chosen
        n_clone = duplicate_rows(params, optimizers, clone, state)
        # clones sit after the originals and are never split
        split = torch.cat([split, torch.zeros(n_clone, dtype=torch.bool)])
        n_split = split_rows(params, optimizers, split, cfg.split_n, cfg.split_scale_div, self.generator, state)
        # prune (radii stats of the new rows are 0, so only the old ones can be oversized on screen)
        with torch.no_grad():
            too_transparent = (torch.sigmoid(params["opacity_logits"]) < cfg.min_opacity).cpu()
            too_big_world = (torch.exp(params["log_scales"]).amax(dim=1) > cfg.max_world_scale * extent).cpu()
        too_big_screen = state["max_radii"] > cfg.max_screen_radius
        prune = too_transparent | too_big_world | too_big_screen
        n_pruned = remove_rows(params, optimizers, prune, state)
        n_left = int(params["means"].shape[0])
        self.reset_stats(state, n_left)
        return {"cloned": n_clone, "split": n_split, "pruned": n_pruned,
                "pruned_opacity": int(too_transparent.sum()),
                "pruned_big": int((too_big_world | too_big_screen).sum()), "gaussians": n_left}

    # --- the project's extra operations -------------------------------------------------
    def add_gaussians(self, params: Params, optimizers: Optimizers, state: dict, new: GaussianModel) -> int:
        """Append spawned Gaussians ``new`` (a random subset if the cap would be exceeded); returns how many."""
        allowed = self.room(params)
        self._note_cap(state, len(new), allowed)
        rows = model_params(new)
        if len(new) > allowed:
            idx = torch.randperm(len(new), generator=self.generator)[:allowed]
            rows = {k: v[idx] for k, v in rows.items()}
        return append_rows(params, optimizers, rows, state)

    def prune_unobserved(self, params: Params, optimizers: Optimizers, state: dict, n_obs: torch.Tensor,
                         newest_kf_ids: list[int]) -> torch.Tensor:
        """MonoGS observation-count prune: drop Gaussians made by ``newest_kf_ids`` seen by < 3 keyframes.

        Returns the bool mask [N before] of the removed rows (callers re-index per-row state with it).
        """
        kf_id = params["kf_id"]
        if not newest_kf_ids or kf_id.numel() == 0:
            return torch.zeros(kf_id.numel(), dtype=torch.bool)
        recent = torch.isin(kf_id, torch.as_tensor(list(newest_kf_ids), dtype=torch.int64))
        mask = recent & (n_obs < self.cfg.min_observations)
        remove_rows(params, optimizers, mask, state)
        return mask

    def prune_transparent(self, params: Params, optimizers: Optimizers, state: dict) -> int:
        """Remove Gaussians with opacity below ``min_opacity`` (the AbsGS prune rule alone); returns how many."""
        with torch.no_grad():
            mask = (torch.sigmoid(params["opacity_logits"]) < self.cfg.min_opacity).cpu()
        return remove_rows(params, optimizers, mask, state)


def state_for_checkpoint(state: dict) -> dict:
    """A copy of ``state`` that later in-place accumulation does not change."""
    return {k: v.clone() if isinstance(v, torch.Tensor) else list(v) if isinstance(v, list) else v
            for k, v in state.items()}
