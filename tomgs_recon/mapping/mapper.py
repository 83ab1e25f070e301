"""Gaussian-splatting mapper with fixed poses (paper § II-B; MonoGS backend as used by Splat-SLAM).

Loop (poses fixed, no pose refinement):

1. Tracker keyframes are visited in order. Each candidate is rendered from the current map and kept
   only if MonoGS's keyframe test passes (:func:`is_new_keyframe`: translation vs. median depth, or
   IoU of the occlusion-aware visible Gaussian sets below ``kf_overlap``); redundant ones are
   dropped (recorded in the log, so held-out selection can treat them as non-keyframes).
2. A kept keyframe spawns Gaussians from its proxy depth (random 1/``spawn_downsample`` of its
   pixels, restricted to pixels the map does not already explain) and enters the MonoGS window
   (:func:`update_window`: overlap-coefficient cutoff, then DSO-style distance criterion).
3. Up to ``iters_per_keyframe`` iterations (fewer once the new keyframe's own L1 plateaus:
   :func:`.schedule.keyframe_done`); each renders ``views_per_iter`` window keyframes (the newest
   always) plus ``random_past`` older ones against eq. (11) plus the isotropic regulariser;
   AbsGS densify/prune every ``densify_every`` iterations (or gsplat's strategies,
   :mod:`.strategy_gsplat`). With ``coarse_factor`` f > 1 they render at 1/f resolution.
4. After the keyframe's iterations: window visibility, MonoGS observation-count prune. Support
   views (inputs flagged ``support``) are kept without the keyframe test, spawn nothing and enter
   the optimisation only as random past views and in the refinement.
5. Refinement, one view per iteration, no isotropic term (MonoGS/Splat-SLAM colour refinement):
   ``final_coarse_per_view`` x N iterations at 1/f (N mapping inputs, or the kept views with
   ``budget_kept_views``; at most ``final_coarse_iterations``), then ``final_per_view`` x N at full size (at most
   ``final_iterations``); each part ends early once its held-in loss plateaus and views are
   drawn by how well they fit (:mod:`.schedule`); densification only during the first
   ``final_densify_fraction`` (default none).

The loop is a resumable state machine: :meth:`Mapper.state_dict` holds everything needed to
continue bit-for-bit in spirit (model, Adam state, strategy statistics, window, progress, RNG
states, log), handed to ``checkpoint_cb`` periodically.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict

import numpy as np
import torch

from tomgs_recon.geometry.camera import PinholeCamera, invert_pose
from tomgs_recon.mapping.appearance import (appearance_grid_shape, appearance_penalty,
                                             apply_appearance, apply_sensor_field, grid_shape,
                                             initial_sensor_field)
from tomgs_recon.mapping.gaussians import GaussianModel, spawn_from_depth
from tomgs_recon.mapping.keyframes import extent_from_median, iou, is_new_keyframe, update_window
from tomgs_recon.mapping.losses import isotropic_loss, map_alone_l1, mapping_loss
from tomgs_recon.mapping.map_config import MapConfig
from tomgs_recon.mapping.raster import rasterize, resolve
from tomgs_recon.mapping.schedule import (HeldIn, epoch_window, keyframe_done, plateaued, refinement_plan,
                                           refinement_view)
from tomgs_recon.mapping.strategy import (apply_params, make_optimizer, make_strategy, model_optimizers,
                                          model_params, state_for_checkpoint)
from tomgs_recon.mapping.views import MappingViews, ViewSource


# --------------------------------------------------------------------------------------------
class Mapper:
    """Resumable mapping state machine (see module docstring)."""

    def __init__(self, images, T_cw, proxy, valid, camera: PinholeCamera, cfg: MapConfig,
                 pixel_mask: np.ndarray | None = None, support: np.ndarray | None = None):
        """``images`` is a :class:`~.views.ViewSource` (``proxy`` and ``valid`` None) or stacked
        arrays [K, H, W] with ``proxy`` and ``valid`` (wrapped in one)."""
        self.backend, self.device = resolve(cfg.backend)
        source = images if isinstance(images, ViewSource) else ViewSource.from_arrays(images, proxy, valid)
        self.T_cw = np.asarray(T_cw, np.float64)
        self.cam = camera
        self.K = camera.K
        self.cfg = cfg
        n, h, w = source.n, source.height, source.width
        if self.T_cw.shape != (n, 4, 4):
            raise ValueError("train_map: images, T_cw, proxy_depth and valid must describe the same K keyframes")
        # support views (photometric only: no depth, no spawning, no keyframe test, no iterations
        # of their own; they join the random past views and the refinement)
        self.support = np.zeros(n, bool) if support is None else np.asarray(support, bool).copy()
        if self.support.shape != (n,):
            raise ValueError(f"train_map: support must be a bool array of the {n} inputs")
        self.support[0] = False           # the first input starts the map
        # static mask (0 = ignore, e.g. the vehicle's hood): no photometric loss, no spawning there
        self.views = MappingViews(source, self.support, pixel_mask, cfg.coarse_factor, camera, self.device)
        self.pixel_mask = self.views.pixel_mask
        self.centres = -np.einsum("kji,kj->ki", self.T_cw[:, :3, :3], self.T_cw[:, :3, 3])
        real = ~self.support
        self.median_depth, pooled = self.views.depth_statistics()
        self.extent = extent_from_median(self.T_cw[real], pooled)
        n_kf = int(real.sum())
        n_coarse, n_full = refinement_plan(cfg, n, self.views.coarse_cam is not None)
        self.n_coarse_final = n_coarse
        self.n_final = n_coarse + n_full
        self.stopped_early: list[int] = []   # refinement iterations at which a part converged
        self.held = HeldIn(np.full(n, np.nan))   # the refinement's convergence signal
        self.last_view_losses: list[tuple[int, float, float]] = []   # (view, l1, l1_map) of the last step
        self.total_planned = cfg.init_iterations + max(n_kf - 1, 0) * cfg.iters_per_keyframe + self.n_final
        self.model = GaussianModel.empty().to(self.device)
        self.opt = make_optimizer(self.model, self._lrs(0))
        gh, gw = appearance_grid_shape(h, w, cfg.appearance)
        self.app = torch.zeros(n, 2, gh, gw, device=self.device, requires_grad=True)
        self.opt_app = torch.optim.Adam([self.app], lr=cfg.appearance.learning_rate())
        # camera-fixed field shared by every frame (gain, offset, drift shape) + per-frame drift amplitude
        fh, fw = grid_shape(h, w, cfg.appearance.sensor_field_px) if cfg.appearance.sensor_field_px > 0 else (0, 0)
        self.field = initial_sensor_field(fh, fw, self.device).requires_grad_(True)
        self.drift = torch.zeros(n, device=self.device, requires_grad=True)
        self.opt_field = self._field_optimizer()
        self.rng = np.random.default_rng(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.strategy = make_strategy(cfg.densification, cfg.strategy, cfg.densify_every, cfg.densify_from,
                                      self.gen, self.device)
        self.strategy_state = self.strategy.initialize_state(self.extent)
        self.next_cand = 0            # next tracker keyframe to consider
        self.kept: list[int] = []     # accepted keyframes (indices into the K inputs)
        self.dropped: list[int] = []  # redundant tracker keyframes
        self.window: list[int] = []   # newest first
        self.vis: dict[int, torch.Tensor] = {}
        self.global_iter = 0
        self.final_iter = 0
        self.phase = "map"
        self.log: dict[str, list] = {"iter": [], "phase": [], "loss": [], "l1": [], "ssim": [], "depth_l1": [],
                                     "l1_map": [], "n_gaussians": [], "events": []}
        self.render_seconds = 0.0
        self.renders = 0

    # --- helpers ------------------------------------------------------------------------
    def _lrs(self, it: int) -> dict[str, float]:
        c = self.cfg
        frac = min(it / max(self.total_planned, 1), 1.0)
        lr_m = c.lr_means * self.extent * math.exp(math.log(0.01) * frac)  # 1.6e-4 -> 1.6e-6
        return {"means": lr_m, "quats": c.lr_quats, "log_scales": c.lr_log_scales,
                "opacity_logits": c.lr_opacity, "gray": c.lr_gray}

    def _set_lr(self) -> None:
        lrs = self._lrs(self.global_iter + self.final_iter)
        for g in self.opt.param_groups:
            g["lr"] = lrs[g["name"]]

    def render(self, k: int, grad: bool = True, cam: PinholeCamera | None = None):
        m = self.model
        cam = cam or self.cam
        t0 = time.perf_counter()
        ctx = torch.enable_grad() if grad else torch.no_grad()
        with ctx:
            out = rasterize(m.means, m.quats, m.scales, m.opacities, m.gray, self.T_cw[k], cam.K,
                            cam.width, cam.height, backend=self.backend, bg=self.cfg.bg)
        self.render_seconds += time.perf_counter() - t0
        self.renders += 1
        return out

    def visibility(self, k: int, out=None) -> torch.Tensor:
        """Occlusion-aware visible set of keyframe ``k``: projected, inside, not behind the surface."""
        n = len(self.model)
        if n == 0:
            return torch.zeros(0, dtype=torch.bool)
        out = out if out is not None else self.render(k, grad=False)
        with torch.no_grad():
            T = torch.as_tensor(self.T_cw[k], dtype=torch.float32)
            z = self.model.means.detach().cpu() @ T[2, :3] + T[2, 3]
            uv = out.means2d.detach().cpu()
            u = uv[:, 0].round().long()
            v = uv[:, 1].round().long()
            inside = (out.radii.cpu() > 0) & (u >= 0) & (u < self.cam.width) & (v >= 0) & (v < self.cam.height)
            dr = out.depth.detach().cpu()[v.clamp(0, self.cam.height - 1), u.clamp(0, self.cam.width - 1)]
            front = (dr <= 0) | (z <= dr * (1 + self.cfg.visibility_depth_tol))
            return inside & front

    def _step(self, views: list[int], iso: bool, densify_ok: bool) -> None:
        """One optimisation iteration over ``views`` (eq. (11) summed + isotropic term)."""
        if len(self.model) == 0:
            return
        self._set_lr()
        self.opt.zero_grad(set_to_none=True)
        outs, parts = [], []
        total = 0.0
        coarse_final = self.final_iter < self.n_coarse_final
        co = self.views.coarse_cam is not None and (self.phase == "map" or (self.phase == "final" and coarse_final))
        cam = self.views.coarse_cam if co else self.cam
        view, pm = (self.views.coarse, self.views.coarse_mask) if co else (self.views.full, self.pixel_mask)
        use_app = self.cfg.appearance.enabled
        grids = self.appearance_grids(views) if use_app else None
        fld = self.sensor_field() if self.field.numel() else None
        amp = self.drift_amplitudes(views) if fld is not None else None
        for j, k in enumerate(views):
            out = self.render(k, cam=cam)
            gray = out.gray if fld is None else apply_sensor_field(out.gray, fld, amp[j])
            gray = apply_appearance(gray, grids[j]) if use_app else gray
            v = view(k)
            loss, p = mapping_loss(gray, out.depth, v.img, v.proxy, v.valid, self.cfg.loss, pixel_mask=pm)
            p["l1_map"] = map_alone_l1(out.gray, v.img, pm)
            total = total + loss
            outs.append(out)
            parts.append(p)
        if iso and self.cfg.loss.lambda_iso > 0:
            vis = torch.zeros(len(self.model), dtype=torch.bool)
            for o in outs:
                vis |= o.radii.cpu() > 0
            if vis.any():
                total = total + self.cfg.loss.lambda_iso * isotropic_loss(self.model.log_scales[vis.to(self.device)])
        if use_app and self.cfg.appearance.weight > 0:
            total = total + self.cfg.appearance.weight * appearance_penalty(grids, self.cfg.appearance.gain_weight)
        if fld is not None and self.cfg.appearance.weight > 0:
            total = total + self.cfg.appearance.weight * (appearance_penalty(fld) + appearance_penalty(amp))
        if use_app:
            self.opt_app.zero_grad(set_to_none=True)
        if fld is not None:
            self.opt_field.zero_grad(set_to_none=True)
        info = {"means2d": [o.means2d for o in outs], "radii": [o.radii for o in outs],
                "width": cam.width, "height": cam.height, "refine_allowed": densify_ok}
        it = self.global_iter + self.final_iter
        # a refinement past its densifying part never reads the densification statistics again
        stats = densify_ok or self.phase == "map" or self.cfg.densification != "tomgs"
        if stats:
            self._surgery(self.strategy.step_pre_backward, it, info)
        t0 = time.perf_counter()
        total.backward()
        self.render_seconds += time.perf_counter() - t0
        info["absgrad"] = [o.absgrad() for o in outs]
        self.opt.step()
        if use_app:
            self.opt_app.step()
        if fld is not None:
            self.opt_field.step()
        with torch.no_grad():
            self.model.gray.clamp_(0.0, 1.0)
        lg = self.log
        lg["iter"].append(it)
        lg["phase"].append(self.phase)
        lg["loss"].append(float(total.detach()) / len(views))
        for key in ("l1", "ssim", "depth_l1", "l1_map"):
            lg.setdefault(key, []).append(float(np.mean([p[key] for p in parts])))
        lg["n_gaussians"].append(len(self.model))
        self.last_view_losses = [(int(k), float(p["l1"]), float(p["l1_map"])) for k, p in zip(views, parts)]
        # after the optimiser step (gsplat calls it before): refinement edits the stepped tensors;
        # the statistics read means2d.grad, which the step leaves alone
        counts = self._surgery(self.strategy.step_post_backward, it, info) if stats else None
        if counts is not None:
            lg["events"].append({"iter": it, "densify": counts})

    def _surgery(self, method, *args):
        """``method(params, optimizers, state, *args)`` of the strategy on the model and its Adam."""
        params = model_params(self.model)
        out = method(params, model_optimizers(self.opt), self.strategy_state, *args)
        apply_params(self.model, params)
        return out

    def appearance_grids(self, views: list[int] | None = None) -> torch.Tensor:
        """Appearance grids of ``views`` (default: the kept keyframes), centred: each channel's mean
        over the kept keyframes and cells is removed, so the map, not the appearance, carries the
        overall gray level and contrast (the one exact map/appearance ambiguity)."""
        kept = self.kept or [0]
        mean = self.app[kept].mean(dim=(0, 2, 3), keepdim=True)[0]
        sel = self.app[views if views is not None else kept]
        return sel - mean

    def sensor_field(self) -> torch.Tensor:
        """The camera-fixed field [3, fh, fw], centred (zero mean per channel: the per-frame terms
        and the map carry the overall level)."""
        return self.field - self.field.mean(dim=(1, 2), keepdim=True)

    def drift_amplitudes(self, views: list[int] | None = None) -> torch.Tensor:
        """Drift amplitudes of ``views`` (default: the kept inputs), centred over the kept ones (their
        mean times the drift shape is a static offset, which the field carries)."""
        kept = self.kept or [0]
        return self.drift[views if views is not None else kept] - self.drift[kept].mean()

    def _field_optimizer(self) -> torch.optim.Adam:
        return torch.optim.Adam([{"params": [self.field], "lr": self.cfg.appearance.lr},
                                 {"params": [self.drift], "lr": self.cfg.appearance.global_lr}])

    def _plan(self) -> tuple[int, int]:
        return refinement_plan(self.cfg, self.views.n, self.views.coarse_cam is not None, len(self.dropped))

    def _replan(self) -> None:
        """After a drop while mapping: the refinement budget loses the dropped view's share, and the
        means' learning-rate decay with it (it still ends where the refinement ends)."""
        if self.phase != "map":
            return
        n_coarse, n_full = self._plan()
        self.total_planned -= self.n_final - (n_coarse + n_full)
        self.n_coarse_final, self.n_final = n_coarse, n_coarse + n_full

    def _views(self) -> list[int]:
        """Views of the next iteration: refinement one (:func:`.schedule.refinement_view`), else the
        newest window keyframe, other window keyframes and ``random_past`` older ones."""
        c = self.cfg
        if self.phase == "final":
            return [refinement_view(self.rng, self.kept, self.held.latest[self.kept], c.final_fit_mix)]
        win = self.window
        views = [win[0]]
        rest = win[1:]
        if rest and c.views_per_iter > 1:
            views += list(self.rng.choice(rest, size=min(c.views_per_iter - 1, len(rest)), replace=False))
        past = [k for k in self.kept if k not in win]
        if past and c.random_past > 0:
            views += list(self.rng.choice(past, size=min(c.random_past, len(past)), replace=False))
        return [int(v) for v in views]

    # --- phases -------------------------------------------------------------------------
    def process_candidate(self, k: int) -> bool:
        """Keyframe test + spawn + window update for tracker keyframe ``k``; True if kept."""
        c = self.cfg
        cand_mask = None
        has_map = bool(self.kept) and len(self.model) > 0
        if has_map:
            out = self.render(k, grad=False)
            vis_k = self.visibility(k, out)
            last = self._last_keyframe()
            if c.covis_filter:
                dist = float(np.linalg.norm(self.centres[k] - self.centres[last]))
                ov = iou(vis_k, self.vis[last])
                if not is_new_keyframe(dist, float(self.median_depth[last]), ov, c):
                    self.dropped.append(k)
                    self._replan()
                    self.log["events"].append({"iter": self.global_iter, "dropped_keyframe": k, "iou": ov})
                    return False
            if c.spawn_uncovered_only:
                a = out.alpha.detach().cpu().numpy()
                d = out.depth.detach().cpu().numpy()
                p = self.views.arrays(k)[1]
                covered = (a > c.spawn_alpha) & (np.abs(d - p) < c.spawn_depth_tol * np.maximum(p, 1e-6))
                cand_mask = ~covered
        else:
            vis_k = torch.zeros(0, dtype=torch.bool)
        ds = c.spawn_downsample if has_map else c.spawn_downsample_first
        new = spawn_from_depth(*self.views.arrays(k), invert_pose(self.T_cw[k]),
                               self.K, ds, self.rng, kf_id=k, candidate_mask=cand_mask)
        if self.kept and self.cfg.appearance.enabled:
            with torch.no_grad():   # tone mapping changes smoothly: start from the previous keyframe's
                self.app[k] = self.app[self.kept[-1]]
                self.drift[k] = self.drift[self.kept[-1]]
        n_before = len(self.model)
        added = self._surgery(self.strategy.add_gaussians, new)
        pad = lambda m: torch.cat([m, torch.zeros(len(self.model) - m.numel(), dtype=torch.bool)])  # noqa: E731
        for kk in list(self.vis):
            self.vis[kk] = pad(self.vis[kk])
        vis_new = pad(vis_k)
        vis_new[n_before:] = True
        self.vis[k] = vis_new
        self.kept.append(k)
        self.window, removed = update_window(self.window, k, self.vis, self.centres, c)
        self.log["events"].append({"iter": self.global_iter, "keyframe": k, "spawned": added,
                                   "window": list(self.window), "removed_from_window": removed})
        return True

    def _last_keyframe(self) -> int:
        """The newest kept input that is not a support view."""
        return next(k for k in reversed(self.kept) if not self.support[k])

    def add_support(self, k: int) -> bool:
        """Support view ``k``: appearance from the previous kept view; kept without the keyframe test,
        never in the window, so no visible set (only window views' sets are read) (True if added)."""
        if not self.kept or len(self.model) == 0:
            self.dropped.append(k)
            self._replan()
            return False
        if self.cfg.appearance.enabled:
            with torch.no_grad():
                self.app[k] = self.app[self.kept[-1]]
                self.drift[k] = self.drift[self.kept[-1]]
        self.kept.append(k)
        self.log["events"].append({"iter": self.global_iter, "support_view": k})
        return True

    def end_of_keyframe(self) -> None:
        """Window visibility and MonoGS observation-count prune after a keyframe's iterations."""
        for kk in self.kept:
            if kk in self.window:
                self.vis[kk] = self.visibility(kk)
            else:   # only window views' sets are read (keyframe test, window update, prune): one
                self.vis.pop(kk, None)   # mask per Gaussian per past view would grow as views x map
        if len(self.window) >= self.cfg.window_size:
            n_obs = torch.stack([self.vis[kk] for kk in self.window]).sum(0)
            newest = sorted(self.window)[-self.cfg.strategy.newest_keyframes:]
            keep_before = len(self.model)
            mask = self._surgery(self.strategy.prune_unobserved, n_obs, newest)
            n = int(mask.sum())
            if n:
                for kk in self.vis:
                    if self.vis[kk].numel() == keep_before:
                        self.vis[kk] = self.vis[kk][~mask]
                self.log["events"].append({"iter": self.global_iter, "obs_pruned": n})

    def run(self, on_step=None, checkpoint_cb=None) -> None:
        """Run to completion (or on from a loaded state); ``on_step()`` after each progress unit."""
        c = self.cfg
        n_kf = self.views.n
        adv = on_step if on_step is not None else (lambda: None)
        while self.phase == "map" and self.next_cand < n_kf:
            k = self.next_cand
            if self.support[k]:
                self.add_support(k)
                self.next_cand += 1
                continue
            first = len(self.model) == 0
            kept = self.process_candidate(k)
            iters = c.init_iterations if first else c.iters_per_keyframe
            n_it, newest = 0, []   # iterations of this keyframe, its own L1 in each
            while kept and n_it < iters and (first or not keyframe_done(newest, n_it, c)):
                self.last_view_losses = []
                self._step(self._views(), iso=True, densify_ok=True)
                self.global_iter, n_it = self.global_iter + 1, n_it + 1
                adv()
                newest += [l1 for _, l1, _ in self.last_view_losses[:1]]
            if kept:
                if n_it < iters:
                    self.log["events"].append({"iter": self.global_iter, "keyframe_converged": k, "iterations": n_it})
                self.end_of_keyframe()
            for _ in range(iters - n_it):   # progress units of skipped iterations
                adv()
            self.next_cand += 1
            if checkpoint_cb and (self.next_cand % max(c.checkpoint_every_keyframes, 1) == 0):
                checkpoint_cb(self.state_dict())
        if self.phase == "map":
            self.phase = "final"
            if checkpoint_cb:
                checkpoint_cb(self.state_dict())
        while self.phase == "final" and self.final_iter < self.n_final:
            if self.final_iter == self.n_coarse_final:   # full size from here: its own losses
                self.held.reset()
            view = self._views()
            dens = self.final_iter < int(self.n_final * c.final_densify_fraction)
            self.last_view_losses = []
            self._step(view, iso=False, densify_ok=dens)
            self.final_iter += 1
            adv()
            self.held.record([(k, l1_map) for k, _, l1_map in self.last_view_losses], self.kept)
            self._convergence_test()
            if checkpoint_cb and self.final_iter % max(c.checkpoint_every_iters, 1) == 0:
                checkpoint_cb(self.state_dict())
        if self.phase == "final":
            n = self._surgery(self.strategy.prune_transparent)   # AbsGS prune rule, no densification
            self.log["events"].append({"iter": self.global_iter + self.final_iter, "final_pruned": n})
            self.phase = "done"
            if checkpoint_cb:
                checkpoint_cb(self.state_dict())

    def _convergence_test(self) -> None:
        """End the current part of the refinement (coarse, then full size) once its held-in loss
        (:func:`.schedule.held_in_loss`, recorded once every view has been rendered in this part) has
        plateaued (:func:`.schedule.plateaued` over windows of :func:`.schedule.epoch_window`)."""
        c = self.cfg
        if c.plateau_tol <= 0 or c.plateau_window <= 0:
            return
        if self.final_iter == self.n_coarse_final:
            return
        coarse = self.final_iter < self.n_coarse_final
        if not plateaued(self.held.series, epoch_window(c, len(self.kept)), c.plateau_tol):
            return
        self.log["events"].append({"iter": self.global_iter + self.final_iter,
                                   "converged": "coarse refinement" if coarse else "refinement"})
        self.stopped_early.append(self.final_iter)
        skipped = (self.n_coarse_final if coarse else self.n_final) - self.final_iter
        self.n_final -= skipped
        self.n_coarse_final = self.final_iter if coarse else self.n_coarse_final
        if self.cfg.plateau_anneal:   # the means' learning-rate decay still ends where the refinement ends
            self.total_planned -= skipped

    # --- checkpointing ------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(), "opt": self.opt.state_dict(),
            "strategy": state_for_checkpoint(self.strategy_state), "rng": self.rng.bit_generator.state,
            "gen": self.gen.get_state(), "next_cand": self.next_cand, "kept": list(self.kept),
            "dropped": list(self.dropped), "window": list(self.window),
            "vis": {int(k): v.clone() for k, v in self.vis.items()}, "global_iter": self.global_iter,
            "final_iter": self.final_iter, "phase": self.phase, "log": self.log,
            "render_seconds": self.render_seconds, "renders": self.renders, "cfg": asdict(self.cfg),
            "app": self.app.detach().clone(), "opt_app": self.opt_app.state_dict(),
            "field": self.field.detach().clone(), "drift": self.drift.detach().clone(),
            "opt_field": self.opt_field.state_dict(),
            "n_coarse_final": self.n_coarse_final, "n_final": self.n_final, "stopped_early": list(self.stopped_early),
            "held_in": self.held.state(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.model = GaussianModel.from_state_dict(d["model"]).to(self.device)
        self.opt = make_optimizer(self.model, self._lrs(0))
        self.opt.load_state_dict(d["opt"])
        self.strategy_state = {**self.strategy.initialize_state(self.extent), **d["strategy"]}
        self.rng.bit_generator.state = d["rng"]
        self.gen.set_state(d["gen"])
        for key in ("next_cand", "global_iter", "final_iter", "phase", "log", "render_seconds", "renders"):
            setattr(self, key, d[key])
        self.kept, self.dropped, self.window = list(d["kept"]), list(d["dropped"]), list(d["window"])
        self.vis = {int(k): v for k, v in d["vis"].items()}
        if "n_final" in d:
            planned = self.n_final
            replanned = sum(self._plan())   # the budget after the saved run's drops
            self.total_planned -= planned - replanned
            self.n_coarse_final, self.n_final = int(d["n_coarse_final"]), int(d["n_final"])
            if self.cfg.plateau_anneal:   # the plan of the run that saved it, early stops included
                self.total_planned -= replanned - self.n_final
            self.stopped_early = [int(v) for v in d["stopped_early"]]
        if "held_in" in d:
            self.held.load(d["held_in"])
        if "app" in d and d["app"].shape == self.app.shape:
            self.app = d["app"].clone().to(self.device).requires_grad_(True)
            self.opt_app = torch.optim.Adam([self.app], lr=self.cfg.appearance.learning_rate())
            self.opt_app.load_state_dict(d["opt_app"])
        if "field" in d and d["field"].shape == self.field.shape and "drift" in d:
            self.field = d["field"].clone().to(self.device).requires_grad_(True)
            self.drift = d["drift"].clone().to(self.device).requires_grad_(True)
            self.opt_field = self._field_optimizer()
            self.opt_field.load_state_dict(d["opt_field"])

    def iterations_done(self) -> int:
        """Progress units completed (for a resumed progress bar)."""
        c = self.cfg
        n_kf = int((~self.support[:self.next_cand]).sum())
        done = c.init_iterations + (n_kf - 1) * c.iters_per_keyframe if n_kf else 0
        return done + self.final_iter


def _all_grids(mapper: Mapper) -> np.ndarray:
    """Centred appearance grids of all K inputs [K, 2, gh, gw] (rows of unkept keyframes zero)."""
    out = np.zeros(tuple(mapper.app.shape), np.float32)
    with torch.no_grad():
        if mapper.kept:
            out[mapper.kept] = mapper.appearance_grids().cpu().numpy()
    return out


def _all_drift(mapper: Mapper) -> np.ndarray:
    out = np.zeros(mapper.drift.shape[0], np.float32)
    with torch.no_grad():
        if mapper.kept:
            out[mapper.kept] = mapper.drift_amplitudes().cpu().numpy()
    return out


def train_map(images, T_cw, proxy_depth, valid, camera: PinholeCamera, cfg: MapConfig | None = None,
              progress=None, resume_state: dict | None = None, checkpoint_cb=None,
              pixel_mask: np.ndarray | None = None, support: np.ndarray | None = None):
    """Optimise a Gaussian map over K keyframes with fixed poses (paper § II-B).

    ``images`` [K,H,W] float in [0,1] (enhanced keyframes), ``T_cw`` [K,4,4] world-to-camera,
    ``proxy_depth`` [K,H,W] (eq. 12–13; 0 = invalid), ``valid`` [K,H,W] bool, ``camera`` at the
    image resolution. Or ``images`` is a :class:`~tomgs_recon.mapping.views.ViewSource` that reads
    each view when the mapper needs it (``proxy_depth``, ``valid`` None): the mapper then keeps
    only its LRU of decoded views, not every view at full size. ``resume_state`` is a :meth:`Mapper.state_dict` from ``checkpoint_cb``.
    ``progress(done, total, info)`` (optional) is called as iterations complete (see
    :mod:`tomgs_recon.stages.progress`). Returns ``(GaussianModel, log)``; ``log`` holds per-iteration losses, events, the kept and
    dropped keyframe indices (into the K inputs), timing and rasterizer throughput, and
    ``log["appearance"]``: the per-keyframe appearance grids [K, 2, gh, gw] (numpy; None when
    ``cfg.appearance.enabled`` is off), with ``log["appearance_cell_px"]``.
    ``support`` (bool [K]) marks photometric-only inputs (frames between sparse tracker keyframes,
    their proxy depth ignored): no keyframe test, no spawning, no iterations of their own; they
    are kept as views for the random past and the refinement (``log["support_used"]``).
    """
    cfg = cfg or MapConfig()
    threads_before = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    try:
        return _train_map(images, T_cw, proxy_depth, valid, camera, cfg, progress, resume_state, checkpoint_cb,
                          pixel_mask, support)
    finally:
        torch.set_num_threads(threads_before)


def _progress_steps(mapper: Mapper, progress):
    """Turn ``progress(done, total, info)`` into the mapper's per-unit ``on_step()``."""
    done = [mapper.iterations_done()]
    progress(done[0], mapper.total_planned, "")

    def on_step() -> None:
        done[0] += 1
        if done[0] % 10 == 0 or done[0] == mapper.total_planned:
            progress(done[0], mapper.total_planned, f"{len(mapper.model)} gaussians")
    return on_step


def _train_map(images, T_cw, proxy_depth, valid, camera, cfg, progress, resume_state, checkpoint_cb,
               pixel_mask=None, support=None):
    t0 = time.perf_counter()
    mapper = Mapper(images, T_cw, proxy_depth, valid, camera, cfg, pixel_mask, support)
    if resume_state is not None:
        mapper.load_state_dict(resume_state)
    mapper.run(_progress_steps(mapper, progress) if callable(progress) else None, checkpoint_cb)
    if callable(progress):   # a converged refinement ends before the planned iterations
        progress(mapper.total_planned, mapper.total_planned, f"{len(mapper.model)} gaussians")
    log = dict(mapper.log)
    log.update({
        "keyframes_used": [int(k) for k in mapper.kept], "keyframes_dropped": [int(k) for k in mapper.dropped],
        "support_used": [int(k) for k in mapper.kept if mapper.support[k]],
        "gaussians": len(mapper.model), "seconds": time.perf_counter() - t0, "backend": mapper.backend,
        "renders": mapper.renders, "render_seconds": mapper.render_seconds,
        "render_ms": 1000.0 * mapper.render_seconds / max(mapper.renders, 1), "extent": mapper.extent,
        "messages": list(mapper.strategy_state["messages"]), "resumed": resume_state is not None,
        "refinement_iterations": int(mapper.final_iter), "refinement_converged_at": list(mapper.stopped_early),
        # per-keyframe appearance grids [K, 2, gh, gw] (rows of unkept keyframes are zero; a numpy
        # array, not JSON: callers write it with tomgs_formats.appearance)
        "appearance": _all_grids(mapper) if cfg.appearance.enabled else None,
        "appearance_cell_px": int(cfg.appearance.cell_px) if cfg.appearance.model == "grid" else 0,
        # camera-fixed field [3, fh, fw] (gain-1, offset, drift shape; numpy) or None, and the
        # per-input drift amplitudes [K] (rows of unkept inputs zero)
        "sensor_field": mapper.sensor_field().detach().cpu().numpy() if mapper.field.numel() else None,
        "sensor_drift": _all_drift(mapper) if mapper.field.numel() else None,
    })
    return mapper.model.detached(), log
