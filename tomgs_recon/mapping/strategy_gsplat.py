"""gsplat's own densification strategies (``DefaultStrategy``, ``MCMCStrategy``) driven by the mapper.

:class:`GsplatStrategy` wraps any object with gsplat's ``Strategy`` interface and hands it the
arguments in the layout gsplat 1.5.x reads (``gsplat/strategy/default.py``, ``mcmc.py``,
``ops.py``; docs/splatting.md §2.2):

* ``params``: name -> per-Gaussian tensor with gsplat's names ``means``, ``quats``, ``scales``
  (log scales) and ``opacities`` (logits) -- the mapper's ``log_scales`` / ``opacity_logits`` under
  gsplat's names (:data:`GSPLAT_NAMES`); ``gray`` and the untrained ``kf_id`` (no optimiser, as
  gsplat's ``check_sanity`` requires) keep their names and follow every row edit.
* ``optimizers``: name -> an optimiser with exactly one parameter group. The mapper keeps one Adam
  with a group per name; :class:`GroupOptimizer` shows one group of it, so gsplat's surgery
  (``param_groups[0]["params"] = [new]``, moments moved in ``state``) edits the mapper's Adam.
* ``info`` (:func:`gsplat_info`): ``means2d`` [C, N, 2] with ``.grad`` (and ``.absgrad``),
  ``radii`` [C, N, 2], ``width``, ``height``, ``n_cameras`` = C, ``gaussian_ids`` None (not packed),
  from the C views of one iteration. The mapper sums the views' losses where gsplat's trainer
  averages a batch of C images, and gsplat multiplies the gradients by ``n_cameras`` to undo that
  average, so the gradients handed over are the per-view gradients / C: the statistic gsplat
  accumulates is then the mapper's per-view gradient in NDC units, as :class:`.AbsGSStrategy`'s.
  The renders report one radius per Gaussian (the larger axis), repeated for both axes: gsplat
  reads only ``radii > 0`` on all axes and the maximum over axes, which that keeps exact.

Schedule: gsplat refines at ``step % refine_every == 0`` and ``step > refine_start_iter``; the
mapper's iteration ``it`` refines at ``(it + 1) % refine_every == 0`` and ``it >= refine_start``,
so gsplat gets ``it + 1`` and refines on the iterations the project's strategy would. Where the
mapper allows no refinement (``info["refine_allowed"]`` false: the refinement phase after
``final_densify_fraction``) gsplat's step is not called at all (no statistics, relocation or noise).
gsplat draws its split and relocation samples from torch's global generator; each call runs under
a forked generator seeded from the mapper's, so a map stays reproducible from its seed.

The mapper's own operations (Gaussians spawned from proxy depth within the Gaussian cap, the
MonoGS observation-count prune, the final opacity prune) stay those of :class:`.AbsGSStrategy`, on
the same tensors, with gsplat's per-Gaussian statistics following their row edits. gsplat's
``DefaultStrategy`` grows without a cap (only spawning respects ``max_gaussians``);
``MCMCStrategy``'s ``cap_max`` is set to it. ``MCMCStrategy`` relocates and perturbs Gaussians
with gsplat's CUDA kernels, so it needs CUDA tensors (the gsplat backend); ``DefaultStrategy`` is
plain torch and also runs with the CPU rasterizers.

gsplat is imported only when a gsplat strategy is made (``pip install "tomgs[gpu]"``).
"""
from __future__ import annotations

import torch

from tomgs_recon.errors import InputError
from tomgs_recon.mapping.strategy import AbsGSStrategy, StrategyConfig
from tomgs_recon.mapping.strategy_ops import Optimizers, Params, groups_of

GSPLAT_NAMES = {"means": "means", "quats": "quats", "log_scales": "scales", "opacity_logits": "opacities"}
"""the mapper's parameter name -> gsplat's (names not listed are the same in both)"""

ROW_STATE = ("grad2d", "count", "radii")
"""gsplat 1.5.x ``DefaultStrategy`` state entries with one row per Gaussian"""

KINDS = {"gsplat-default": "DefaultStrategy", "gsplat-mcmc": "MCMCStrategy"}
"""``MapConfig.densification`` value -> gsplat strategy class"""

_NEVER = 2 ** 31
"""a refine stop step no map reaches (the mapper's ``refine_allowed`` ends densification)"""


class GroupOptimizer:
    """One parameter group of an optimiser, seen as an optimiser with that group alone (gsplat's
    strategies need one group per optimiser); ``state`` is the whole optimiser's."""

    def __init__(self, optimizer: torch.optim.Optimizer, group: dict):
        self.optimizer = optimizer
        self.param_groups = [group]

    @property
    def state(self):
        return self.optimizer.state


def gsplat_params(params: Params, device: torch.device | None = None) -> Params:
    """``params`` under gsplat's names (same tensors; ``kf_id`` moved to ``device`` if given)."""
    out = {GSPLAT_NAMES.get(k, k): v for k, v in params.items()}
    if device is not None and "kf_id" in out:
        out["kf_id"] = out["kf_id"].to(device)
    return out


def gsplat_optimizers(params: Params, optimizers: Optimizers) -> dict[str, GroupOptimizer]:
    """gsplat-style optimisers (one group each, under gsplat's names) over the mapper's Adam."""
    out = {}
    for name, opt in optimizers.items():
        groups = groups_of(opt, name, params[name])
        if len(groups) != 1:
            raise ValueError(f"optimizer for {name!r} holds {len(groups)} matching parameter groups, expected 1")
        out[GSPLAT_NAMES.get(name, name)] = GroupOptimizer(opt, groups[0])
    return out


def tomgs_params(gs_params: Params, params: Params) -> None:
    """Write gsplat's edited tensors back into ``params`` (mapper names; ``kf_id`` on the CPU)."""
    for name in list(params):
        t = gs_params[GSPLAT_NAMES.get(name, name)]
        params[name] = t.detach().cpu() if name == "kf_id" else t


def _views(x) -> list[torch.Tensor]:
    return [x] if isinstance(x, torch.Tensor) else list(x)


def gsplat_info(info: dict) -> dict:
    """The mapper's per-iteration ``info`` (one ``means2d``/``radii``/``absgrad`` per view, after
    backward) in gsplat's non-packed layout (module docstring)."""
    means2d = _views(info["means2d"])
    radii = _views(info["radii"])
    c = len(means2d)
    grads = [m.grad if m.grad is not None else torch.zeros_like(m) for m in means2d]
    absgrads = _views(info["absgrad"])
    m2 = torch.stack([m.detach() for m in means2d]).requires_grad_(True)
    m2.grad = torch.stack([g.detach() for g in grads]).to(m2.dtype) / c
    m2.absgrad = torch.stack([a.detach().to(m2.device, m2.dtype) for a in absgrads]) / c
    r = torch.stack([x.detach().to(m2.device) for x in radii])
    return {"means2d": m2, "radii": torch.stack([r, r], -1), "width": int(info["width"]),
            "height": int(info["height"]), "n_cameras": c, "gaussian_ids": None}


def _import_strategies(kind: str):
    try:
        import gsplat.strategy as strategies
    except ImportError as exc:
        raise InputError(f"--strategy {kind}: needs the gsplat package (pip install -e '.[gpu]'): {exc}") from exc
    return strategies


def gsplat_strategy(kind: str, cfg: StrategyConfig, refine_every: int, refine_start: int):
    """gsplat's strategy object for ``kind`` with the mapper's schedule and the rules both share
    (clone/split gradient and scale boundary, opacity and world-size prune, cap); the rest at
    gsplat's defaults."""
    if kind not in KINDS:
        raise InputError(f"--strategy {kind}: choose tomgs, {', '.join(KINDS)}")
    cls = getattr(_import_strategies(kind), KINDS[kind])
    every = max(int(refine_every), 1)
    if kind == "gsplat-mcmc":
        return cls(cap_max=cfg.max_gaussians, refine_every=every, refine_start_iter=int(refine_start),
                   refine_stop_iter=_NEVER, min_opacity=cfg.min_opacity)
    return cls(grow_grad2d=cfg.grad_threshold, grow_scale3d=cfg.percent_dense, prune_opa=cfg.min_opacity,
               prune_scale3d=cfg.max_world_scale, refine_every=every, refine_start_iter=int(refine_start),
               refine_stop_iter=_NEVER)


class GsplatStrategy:
    """A gsplat ``Strategy`` (``DefaultStrategy``, ``MCMCStrategy`` or one of the same interface)
    behind the mapper's strategy calls (module docstring). ``refine_every <= 0`` never refines."""

    def __init__(self, strategy, cfg: StrategyConfig | None = None, generator: torch.Generator | None = None,
                 device: torch.device | str = "cpu", refine_every: int = 1):
        self.gs = strategy
        self.cfg = cfg or StrategyConfig()
        self.generator = generator or torch.Generator().manual_seed(0)
        self.device = torch.device(device)
        self.enabled = int(refine_every) > 0
        self.mcmc = type(strategy).__name__ == "MCMCStrategy"
        if self.mcmc and self.device.type != "cuda":
            raise InputError("--strategy gsplat-mcmc needs CUDA tensors (gsplat's MCMC relocation and noise are "
                             "CUDA kernels): use --backend gsplat on a GPU, or --strategy gsplat-default / tomgs")
        self.extra = AbsGSStrategy(self.cfg, generator=self.generator)

    def initialize_state(self, scene_scale: float = 1.0) -> dict:
        """gsplat's state, plus the scene extent, the cap flag and the messages the mapper reports."""
        st = self.gs.initialize_state() if self.mcmc else self.gs.initialize_state(scene_scale=float(scene_scale))
        return {**st, "scene_scale": float(scene_scale), "cap_hit": False, "messages": []}

    def check_sanity(self, params: Params, optimizers: Optimizers) -> None:
        self.gs.check_sanity(gsplat_params(params), gsplat_optimizers(params, optimizers))

    def step_pre_backward(self, params: Params, optimizers: Optimizers, state: dict, step: int,
                          info: dict) -> None:
        """Keep the views' ``means2d`` gradients (what gsplat's ``step_pre_backward`` does for its one tensor)."""
        for m in _views(info["means2d"]):
            if m.requires_grad and not m.is_leaf:
                m.retain_grad()

    def refines(self, step: int) -> bool:
        """True if gsplat refines at mapper iteration ``step`` (gsplat's own test on ``step + 1``)."""
        s, g = step + 1, self.gs
        every = int(getattr(g, "refine_every", 0))
        return (self.enabled and every > 0 and getattr(g, "refine_start_iter", 0) < s
                < getattr(g, "refine_stop_iter", _NEVER) and s % every == 0)

    def step_post_backward(self, params: Params, optimizers: Optimizers, state: dict, step: int,
                           info: dict) -> dict | None:
        """gsplat's ``step_post_backward`` at ``step + 1``; the Gaussian counts on a refine step, else None."""
        if not self.enabled or not info.get("refine_allowed", True) or len(params["means"]) == 0:
            return None
        dev = params["means"].device
        for k in ROW_STATE:
            if isinstance(state.get(k), torch.Tensor):
                state[k] = state[k].to(dev)
        gp = gsplat_params(params, dev)
        go = gsplat_optimizers(params, optimizers)
        n0 = int(params["means"].shape[0])
        kwargs = {"lr": float(go["means"].param_groups[0]["lr"])} if self.mcmc else {"packed": False}
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.generator))
        with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
            torch.manual_seed(seed)
            self.gs.step_post_backward(gp, go, state, step + 1, gsplat_info(info), **kwargs)
        tomgs_params(gp, params)
        if not self.refines(step):
            return None
        return {"gsplat": type(self.gs).__name__, "before": n0, "gaussians": int(params["means"].shape[0])}

    # --- the mapper's own operations, with gsplat's per-Gaussian statistics following the rows ---
    def _extra(self, method, params: Params, optimizers: Optimizers, state: dict, *args):
        """``method`` on the row statistics alone: gsplat's other state tensors (MCMC's binomial
        table) are not per Gaussian, whatever their length."""
        view = {k: state[k] for k in (*ROW_STATE, "cap_hit", "messages") if state.get(k) is not None}
        out = method(params, optimizers, view, *args)
        state.update(view)
        return out

    def add_gaussians(self, params: Params, optimizers: Optimizers, state: dict, new) -> int:
        return self._extra(self.extra.add_gaussians, params, optimizers, state, new)

    def prune_unobserved(self, params: Params, optimizers: Optimizers, state: dict, n_obs: torch.Tensor,
                         newest_kf_ids: list[int]) -> torch.Tensor:
        return self._extra(self.extra.prune_unobserved, params, optimizers, state, n_obs, newest_kf_ids)

    def prune_transparent(self, params: Params, optimizers: Optimizers, state: dict) -> int:
        return self._extra(self.extra.prune_transparent, params, optimizers, state)
