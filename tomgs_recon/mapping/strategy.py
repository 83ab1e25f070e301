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

Every add/remove edits the optimiser's parameters *and* Adam moments (exp_avg, exp_avg_sq) row by
row, so the surviving Gaussians keep their optimiser state and new ones start from zero moments.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from tomgs_recon.mapping.gaussians import PARAM_NAMES, GaussianModel
from tomgs_recon.mapping.raster import quat_to_rotmat


@dataclass
class StrategyConfig:
    """AbsGS / MonoGS densification and pruning parameters."""

    grad_threshold: float = 0.0002      # clone: mean signed 2-D grad (NDC) (AbsGS densify_grad_threshold)
    absgrad_threshold: float = 0.0004   # split: mean abs 2-D grad (NDC) (AbsGS densify_grad_abs_threshold)
    percent_dense: float = 0.01         # clone/split boundary × extent (3DGS/MonoGS 0.01; AbsGS 0.001)
    min_opacity: float = 0.05           # prune below (project value; AbsGS 0.005, MonoGS 0.7)
    max_screen_radius: float = 20.0     # prune if max 2-D radius > 20 px (AbsGS/MonoGS size_threshold)
    max_world_scale: float = 0.1        # prune if max scale > 0.1 × extent (AbsGS/MonoGS)
    split_n: int = 2                    # AbsGS N=2
    split_scale_div: float = 1.6        # 0.8·N (3DGS)
    min_observations: int = 3           # MonoGS: remove if fewer than 3 window keyframes observe it
    newest_keyframes: int = 3           # ... and it was created by one of the 3 newest keyframes
    max_gaussians: int = 300_000        # hard cap (bounded memory; MonoGS #7/#31, gsplat #488)


def make_optimizer(model: GaussianModel, lrs: dict[str, float]) -> torch.optim.Adam:
    """Adam with one parameter group per tensor (named like the model field), eps 1e-15 (MonoGS)."""
    groups = []
    for k in PARAM_NAMES:
        t = getattr(model, k).detach().clone().requires_grad_(True)
        setattr(model, k, t)
        groups.append({"params": [t], "lr": float(lrs[k]), "name": k})
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


class AbsGSStrategy:
    """Gradient statistics + densify/prune operations on a :class:`GaussianModel` and its Adam.

    Model parameters and Adam moments may live on any device (CUDA with the gsplat backend); the
    statistics, masks and ``kf_id`` are kept on the CPU.
    """

    def __init__(self, cfg: StrategyConfig | None = None):
        self.cfg = cfg or StrategyConfig()
        self.grad_accum = torch.zeros(0)
        self.absgrad_accum = torch.zeros(0)
        self.count = torch.zeros(0)
        self.max_radii = torch.zeros(0)
        self.cap_hit = False
        self.messages: list[str] = []

    # --- statistics ---------------------------------------------------------------------
    def reset_stats(self, n: int) -> None:
        self.grad_accum = torch.zeros(n)
        self.absgrad_accum = torch.zeros(n)
        self.count = torch.zeros(n)
        self.max_radii = torch.zeros(n)

    def _ensure(self, n: int) -> None:
        if self.grad_accum.numel() != n:
            self.reset_stats(n)

    def accumulate(self, means2d_grad: torch.Tensor, absgrad: torch.Tensor, radii: torch.Tensor,
                   width: int, height: int) -> None:
        """Add one view's gradients (pixel units, [N,2]) for the visible Gaussians (radii > 0)."""
        n = radii.shape[0]
        self._ensure(n)
        radii = radii.detach().cpu()
        vis = radii.reshape(n, -1).amax(dim=1) > 0
        ndc = torch.tensor([width / 2.0, height / 2.0])
        g = (means2d_grad.detach().float().cpu() * ndc).norm(dim=-1)
        a = (absgrad.detach().float().cpu() * ndc).norm(dim=-1)
        self.grad_accum += torch.where(vis, g, torch.zeros_like(g))
        self.absgrad_accum += torch.where(vis, a, torch.zeros_like(a))
        self.count += vis.float()
        r = radii.reshape(n, -1).amax(dim=1).float()
        self.max_radii = torch.maximum(self.max_radii, torch.where(vis, r, torch.zeros_like(r)))

    def accumulate_render(self, out, width: int, height: int) -> None:
        """:meth:`accumulate` from a ``RenderOutput`` after ``backward()``."""
        g = out.means2d.grad
        if g is None:
            g = torch.zeros_like(out.means2d)
        self.accumulate(g, out.absgrad(), out.radii, width, height)

    # --- tensor surgery -----------------------------------------------------------------
    def edit(self, model: GaussianModel, opt: torch.optim.Adam | None, keep: torch.Tensor,
             add: GaussianModel | None = None) -> None:
        """Keep rows ``keep`` (bool [N]) and append ``add``; Adam moments and stats follow."""
        keep = keep.bool()
        n_add = 0 if add is None else len(add)
        new_params: dict[str, torch.Tensor] = {}
        for k in PARAM_NAMES:
            old = getattr(model, k)
            parts = [old.detach()[keep.to(old.device)]]
            if n_add:
                parts.append(getattr(add, k).detach().to(device=old.device, dtype=old.dtype))
            new_params[k] = torch.cat(parts).requires_grad_(old.requires_grad)
        if opt is not None:
            for group in opt.param_groups:
                old = group["params"][0]
                name = group["name"]
                new = new_params[name]
                if not new.requires_grad:
                    new.requires_grad_(True)
                st = opt.state.pop(old, None)
                if st:
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in st:
                            m = st[key][keep.to(st[key].device)]
                            if n_add:
                                m = torch.cat([m, torch.zeros((n_add,) + m.shape[1:], dtype=m.dtype,
                                                              device=m.device)])
                            st[key] = m
                    opt.state[new] = st
                group["params"][0] = new
        kf = [model.kf_id[keep]] + ([add.kf_id.cpu()] if n_add else [])
        model.set_params(new_params, torch.cat(kf))
        z = torch.zeros(n_add)
        self.grad_accum = torch.cat([self.grad_accum[keep], z]) if self.grad_accum.numel() == keep.numel() else torch.zeros(len(model))
        self.absgrad_accum = torch.cat([self.absgrad_accum[keep], z]) if self.absgrad_accum.numel() == keep.numel() else torch.zeros(len(model))
        self.count = torch.cat([self.count[keep], z]) if self.count.numel() == keep.numel() else torch.zeros(len(model))
        self.max_radii = torch.cat([self.max_radii[keep], z]) if self.max_radii.numel() == keep.numel() else torch.zeros(len(model))

    def room(self, model: GaussianModel) -> int:
        return max(0, self.cfg.max_gaussians - len(model))

    def _note_cap(self, wanted: int, allowed: int) -> None:
        if wanted > allowed:
            if not self.cap_hit:
                self.messages.append(
                    f"Gaussian cap reached ({self.cfg.max_gaussians}): {wanted - allowed} new Gaussians dropped; "
                    f"further growth is limited (raise --max-gaussians to allow more)")
            self.cap_hit = True

    def add(self, model: GaussianModel, opt: torch.optim.Adam | None, new: GaussianModel,
            generator: torch.Generator | None = None) -> int:
        """Append ``new`` (random subset if the cap would be exceeded); returns the number added."""
        allowed = self.room(model)
        self._note_cap(len(new), allowed)
        if len(new) > allowed:
            idx = torch.randperm(len(new), generator=generator)[:allowed]
            new = GaussianModel(**{k: getattr(new, k)[idx] for k in PARAM_NAMES}, kf_id=new.kf_id[idx])
        if len(new) == 0:
            return 0
        self.edit(model, opt, torch.ones(len(model), dtype=torch.bool), new)
        return len(new)

    def remove(self, model: GaussianModel, opt: torch.optim.Adam | None, mask: torch.Tensor) -> int:
        n = int(mask.sum())
        if n:
            self.edit(model, opt, ~mask.bool())
        return n

    # --- AbsGS --------------------------------------------------------------------------
    def densify_and_prune(self, model: GaussianModel, opt: torch.optim.Adam | None, extent: float,
                          generator: torch.Generator | None = None) -> dict[str, int]:
        """One AbsGS densify + prune step from the accumulated statistics (then reset them)."""
        cfg = self.cfg
        n = len(model)
        self._ensure(n)
        denom = self.count.clamp(min=1)
        mean_g = torch.where(self.count > 0, self.grad_accum / denom, torch.zeros_like(denom))
        mean_a = torch.where(self.count > 0, self.absgrad_accum / denom, torch.zeros_like(denom))
        with torch.no_grad():
            max_scale = model.scales.amax(dim=1).cpu()
        small = max_scale <= cfg.percent_dense * extent
        clone = small & (mean_g >= cfg.grad_threshold)
        split = (~small) & (mean_a >= cfg.absgrad_threshold)
        # cap: prioritise the largest gradients
        budget = self.room(model)
        want = int(clone.sum()) + int(split.sum()) * (cfg.split_n - 1)
        if want > budget:
            self._note_cap(want, budget)
            score = torch.where(clone, mean_g / cfg.grad_threshold,
                                torch.where(split, mean_a / cfg.absgrad_threshold, torch.zeros_like(mean_g)))
            cost = torch.where(split, float(cfg.split_n - 1), 1.0) * (clone | split).float()
            order = torch.argsort(score, descending=True)
            cum = torch.cumsum(cost[order], 0)
            chosen = torch.zeros(n, dtype=torch.bool)
            chosen[order[cum <= budget]] = True
            clone &= chosen
            split &= chosen
        p = {k: getattr(model, k).detach().cpu() for k in PARAM_NAMES}
        # clone: exact copies (3DGS densify_and_clone)
        ci = torch.nonzero(clone).squeeze(1)
        cloned = GaussianModel(**{k: p[k][ci].clone() for k in PARAM_NAMES}, kf_id=model.kf_id[ci].clone())
        # split: split_n samples from each parent, scales / 1.6, parent removed
        si = torch.nonzero(split).squeeze(1)
        k_n = cfg.split_n
        if si.numel():
            s = torch.exp(p["log_scales"][si]).repeat(k_n, 1)
            R = quat_to_rotmat(p["quats"][si]).repeat(k_n, 1, 1)
            eps = torch.randn(s.shape, generator=generator) * s
            new_means = (R @ eps[..., None])[..., 0] + p["means"][si].repeat(k_n, 1)
            splitted = GaussianModel(
                means=new_means, quats=p["quats"][si].repeat(k_n, 1),
                log_scales=torch.log(s / cfg.split_scale_div),
                opacity_logits=p["opacity_logits"][si].repeat(k_n), gray=p["gray"][si].repeat(k_n),
                kf_id=model.kf_id[si].repeat(k_n))
            new = cloned.cat(splitted)
        else:
            new = cloned
        keep = ~split
        self.edit(model, opt, keep, new if len(new) else None)
        # prune (radii stats of the new rows are 0, so only the old ones can be oversized on screen)
        with torch.no_grad():
            too_transparent = (model.opacities < cfg.min_opacity).cpu()
            too_big_world = (model.scales.amax(dim=1) > cfg.max_world_scale * extent).cpu()
        too_big_screen = self.max_radii > cfg.max_screen_radius
        prune = too_transparent | too_big_world | too_big_screen
        n_pruned = self.remove(model, opt, prune)
        self.reset_stats(len(model))
        return {"cloned": int(ci.numel()), "split": int(si.numel()), "pruned": n_pruned,
                "pruned_opacity": int(too_transparent.sum()),
                "pruned_big": int((too_big_world | too_big_screen).sum()), "gaussians": len(model)}

    def prune_unobserved(self, model: GaussianModel, opt: torch.optim.Adam | None, n_obs: torch.Tensor,
                         newest_kf_ids: list[int]) -> torch.Tensor:
        """MonoGS observation-count prune: drop Gaussians made by ``newest_kf_ids`` seen by < 3 keyframes.

        Returns the bool mask [N before] of the removed rows (callers re-index per-row state with it).
        """
        if not newest_kf_ids or len(model) == 0:
            return torch.zeros(len(model), dtype=torch.bool)
        recent = torch.isin(model.kf_id, torch.as_tensor(list(newest_kf_ids), dtype=torch.int64))
        mask = recent & (n_obs < self.cfg.min_observations)
        self.remove(model, opt, mask)
        return mask

    # --- serialisation ------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"grad_accum": self.grad_accum, "absgrad_accum": self.absgrad_accum, "count": self.count,
                "max_radii": self.max_radii, "cap_hit": self.cap_hit, "messages": list(self.messages)}

    def load_state_dict(self, d: dict) -> None:
        self.grad_accum = d["grad_accum"]
        self.absgrad_accum = d["absgrad_accum"]
        self.count = d["count"]
        self.max_radii = d["max_radii"]
        self.cap_hit = bool(d["cap_hit"])
        self.messages = list(d["messages"])
