"""Co-visibility factor graph over keyframes (DROID-SLAM ``factor_graph.py`` semantics).

State: keyframe poses ``T_cw`` (K, 4, 4) float64, 1/8-grid disparities (K, h, w), optional prior
disparities and per-keyframe DSO affine (theta, gamma). Keyframes are addressed by *slot ids*
(unique, never reused: what the update operator sees) and by *positions* (their order in time,
what the solver indexes). Edges live as slot-id pairs:

* **active** edges are re-estimated by the update operator at every update;
* **inactive** edges (older than the window) keep their last target and weight and are reused as
  fixed measurements when both endpoints are inside the optimisation window (minus 3).

The graph's methods are the only writers of this state: the frontend rolls a failed keyframe try
back with :meth:`FactorGraph.snapshot` / :meth:`FactorGraph.restore` and moves a relocalised
segment with :meth:`FactorGraph.move_segment`; the backend calls :meth:`FactorGraph.rescale` and
:meth:`FactorGraph.replace_edges`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from tomgs_recon.tracking.ba import BAInfo, BAOptions, dense_ba, student_t_weights
from tomgs_recon.tracking.dso import (DSOConfig, align_scale_shift, dso_step, fit_spread, keyframe_weight,
                                      multiview_consistency, prior_weights)
from tomgs_recon.tracking.operator import UpdateOperator
from tomgs_recon.tracking.projective import projective_transform


@dataclass
class GraphState:
    """Copies of a :class:`FactorGraph`'s keyframes and edges, for :meth:`FactorGraph.restore`
    (a failed keyframe try rolls the graph back to it)."""

    slots: list[int]
    frames: list[int]
    poses: torch.Tensor
    disps: torch.Tensor
    prior: torch.Tensor | None
    theta: torch.Tensor
    gamma: torch.Tensor
    dso_good: torch.Tensor
    edges: list[tuple[int, int]]
    inactive: dict
    last_meas: dict
    age: dict


@dataclass
class UpdateStats:
    iterations: int = 0
    last: BAInfo | None = None
    history: list = field(default_factory=list)


class FactorGraph:
    """Keyframe state + edges + the update loop (operator step, DBA, optional DSO)."""

    def __init__(self, operator: UpdateOperator, intr: torch.Tensor, h: int, w: int,
                 dso: DSOConfig | None = None, mask: np.ndarray | None = None):
        self.op = operator
        self.intr = intr.to(torch.float64)
        self.h, self.w = h, w
        self.dso_cfg = dso
        self.mask = mask
        self.slots: list[int] = []          # slot id per position
        self.frames: list[int] = []         # frame index per position
        self.poses = torch.zeros(0, 4, 4, dtype=torch.float64)
        self.disps = torch.zeros(0, h, w, dtype=torch.float64)
        self.prior: torch.Tensor | None = None
        self.theta = torch.zeros(0, dtype=torch.float64)
        self.gamma = torch.zeros(0, dtype=torch.float64)
        self.dso_good = torch.zeros(0, dtype=torch.bool)
        self.dso_fit: dict[int, tuple[float, float, bool]] = {}  # slot -> (weight, spread, bad) of its last fit
        self.dso_off = False                # the prior was judged poor for this sequence
        self.edges: list[tuple[int, int]] = []              # active, slot ids
        self.inactive: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self.last_meas: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self.age: dict[tuple[int, int], int] = {}
        self._next_slot = 0
        self.stats = UpdateStats()

    # --- keyframes -----------------------------------------------------------------------
    @property
    def K(self) -> int:
        return len(self.slots)

    def pos(self, slot: int) -> int:
        return self.slots.index(slot)

    def add_keyframe(self, frame: int, image: np.ndarray, pose: torch.Tensor, disp: torch.Tensor,
                     prior: torch.Tensor | None = None) -> int:
        slot = self._next_slot
        self._next_slot += 1
        self.op.add_frames([slot], image[None], self.mask)
        self.slots.append(slot)
        self.frames.append(int(frame))
        self.poses = torch.cat([self.poses, pose.to(torch.float64)[None]])
        self.disps = torch.cat([self.disps, disp.to(torch.float64)[None]])
        if prior is not None:
            p = prior.to(torch.float64)[None]
            self.prior = p if self.prior is None else torch.cat([self.prior, p])
        self.theta = torch.cat([self.theta, torch.tensor([float("nan")], dtype=torch.float64)])
        self.gamma = torch.cat([self.gamma, torch.zeros(1, dtype=torch.float64)])
        self.dso_good = torch.cat([self.dso_good, torch.zeros(1, dtype=torch.bool)])
        return slot

    def remove_keyframe(self, position: int) -> None:
        slot = self.slots[position]
        keep = [k for k in range(self.K) if k != position]
        self.slots.pop(position)
        self.frames.pop(position)
        self.poses = self.poses[keep]
        self.disps = self.disps[keep]
        if self.prior is not None:
            self.prior = self.prior[keep]
        self.theta, self.gamma, self.dso_good = self.theta[keep], self.gamma[keep], self.dso_good[keep]
        self.edges = [e for e in self.edges if slot not in e]
        for d in (self.inactive, self.last_meas, self.age):
            for e in [e for e in d if slot in e]:
                del d[e]
        self.op.remove_frames([slot])

    def set_disparity(self, position: int, disp: torch.Tensor) -> None:
        """Replace one keyframe's disparity (e.g. a triangulated one for the constant start)."""
        self.disps[position] = disp.to(self.disps.dtype)

    def set_pose(self, position: int, pose: torch.Tensor) -> None:
        """Replace one keyframe's world-to-camera pose (e.g. its centre held during its first updates)."""
        self.poses[position] = pose.to(self.poses.dtype)

    def move_segment(self, lo: int, poses: torch.Tensor, s: float) -> None:
        """Place keyframes ``[lo, K)`` at ``poses`` with their disparities and DSO affine over
        ``s``: the segment under a similarity of scale ``s``."""
        seg = slice(lo, self.K)
        self.poses = self.poses.clone()
        self.poses[seg] = poses
        self.disps = self.disps.clone()
        self.disps[seg] = self.disps[seg] / s
        self.theta, self.gamma = self.theta.clone(), self.gamma.clone()
        self.theta[seg], self.gamma[seg] = self.theta[seg] / s, self.gamma[seg] / s

    def place_keyframes(self, poses: torch.Tensor, s: torch.Tensor) -> None:
        """Place every keyframe at ``poses`` (K, 4, 4) with its disparity and DSO affine times
        ``s`` (K,): each keyframe under a similarity of its own (a loop-closure correction)."""
        self.poses = poses.to(self.poses.dtype).clone()
        self.disps = self.disps * s.to(self.disps.dtype)[:, None, None]
        self.theta = self.theta * s.to(self.theta.dtype)
        self.gamma = self.gamma * s.to(self.gamma.dtype)

    def rescale(self, s: float) -> None:
        """Scale the map by ``s`` (translations times ``s``, disparities and their DSO affine over
        ``s``): the reprojections stay the same."""
        self.disps = self.disps / s
        self.poses = self.poses.clone()
        self.poses[:, :3, 3] *= s
        self.theta = self.theta / s
        self.gamma = self.gamma / s

    # --- snapshots -----------------------------------------------------------------------
    def snapshot(self) -> GraphState:
        """Copies of the keyframe state and edges. The DSO fits, slot counter, update statistics
        and the operator's state are not part of it: a restored graph keeps them."""
        return GraphState(slots=list(self.slots), frames=list(self.frames), poses=self.poses.clone(),
                          disps=self.disps.clone(), prior=None if self.prior is None else self.prior.clone(),
                          theta=self.theta.clone(), gamma=self.gamma.clone(), dso_good=self.dso_good.clone(),
                          edges=list(self.edges), inactive=dict(self.inactive),
                          last_meas=dict(self.last_meas), age=dict(self.age))

    def restore(self, s: GraphState) -> None:
        """Return to ``s`` (it stays valid for another restore); keyframes added since are removed
        from the operator too."""
        removed = [sl for sl in self.slots if sl not in s.slots]
        if removed:
            self.op.remove_frames(removed)
        self.slots, self.frames = list(s.slots), list(s.frames)
        self.poses, self.disps = s.poses.clone(), s.disps.clone()
        self.edges, self.inactive = list(s.edges), dict(s.inactive)
        self.theta, self.gamma, self.dso_good = s.theta.clone(), s.gamma.clone(), s.dso_good.clone()
        self.prior = None if s.prior is None else s.prior.clone()
        self.age, self.last_meas = dict(s.age), dict(s.last_meas)

    # --- edges ---------------------------------------------------------------------------
    def add_edges(self, pairs: list[tuple[int, int]]) -> None:
        """Add active edges between positions (both given directions), skipping duplicates."""
        have = set(self.edges)
        for a, b in pairs:
            e = (self.slots[a], self.slots[b])
            if a != b and e not in have:
                self.edges.append(e)
                self.age[e] = 0
                have.add(e)
                self.inactive.pop(e, None)

    def retire_edges(self, min_position: int) -> None:
        """Move active edges with an endpoint older than ``min_position`` to the inactive store."""
        old_slots = set(self.slots[:max(0, min_position)])
        keep = []
        for e in self.edges:
            if e[0] in old_slots or e[1] in old_slots:
                if e in self.last_meas:
                    # copies: the measurement is a view of its update's (E, h, w, 2) batch, which
                    # it would otherwise keep alive for as long as the edge stays inactive
                    t, w = self.last_meas.pop(e)
                    self.inactive[e] = (t.clone(), w.clone())
                self.op.reset_edges(torch.tensor([e[0]]), torch.tensor([e[1]]))
            else:
                keep.append(e)
        self.edges = keep

    def replace_edges(self, pairs: list[tuple[int, int]]) -> None:
        """Make ``pairs`` (positions, as given) the first active edges; every edge held so far,
        active or inactive, follows as an active edge again (re-estimated by the operator, not
        reused as a fixed measurement)."""
        old = set(self.edges) | set(self.inactive)
        self.inactive = {}
        self.edges = []
        self.add_edges(pairs)
        idx = {s: k for k, s in enumerate(self.slots)}
        self.add_edges([(idx[a], idx[b]) for a, b in old if a in idx and b in idx])

    def edge_positions(self, edges: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
        idx = {s: k for k, s in enumerate(self.slots)}
        ii = torch.tensor([idx[a] for a, _ in edges], dtype=torch.long)
        jj = torch.tensor([idx[b] for _, b in edges], dtype=torch.long)
        return ii, jj

    # --- update --------------------------------------------------------------------------
    def operator_step(self):
        """Operator update on the active edges -> (ii, jj, target, weight, eta per keyframe | None)."""
        ii, jj = self.edge_positions(self.edges)
        coords, _ = projective_transform(self.poses, self.disps, self.intr, ii, jj)
        sl_i = torch.tensor([self.slots[k] for k in ii.tolist()], dtype=torch.long)
        sl_j = torch.tensor([self.slots[k] for k in jj.tolist()], dtype=torch.long)
        out = self.op.step(sl_i, sl_j, coords.to(torch.float32))
        tgt64, wgt64 = out.target.to(torch.float64), out.weight.to(torch.float64)
        for e, edge in enumerate(self.edges):
            self.last_meas[edge] = (tgt64[e], wgt64[e])
        eta = None
        if out.eta is not None:
            eta = torch.zeros(self.K, self.h, self.w, dtype=torch.float64)
            cnt = torch.zeros(self.K, dtype=torch.float64)
            eta.index_add_(0, ii, out.eta.to(torch.float64))
            cnt.index_add_(0, ii, torch.ones(ii.numel(), dtype=torch.float64))
            eta = eta / cnt.clamp_min(1)[:, None, None]
            eta = 0.2 * eta + 1e-7
        return ii, jj, tgt64, wgt64, eta

    def measurements(self, t0: int, ii, jj, target, weight):
        """Active measurements plus inactive ones with both endpoints >= t0 - 3."""
        if not self.inactive:
            return ii, jj, target, weight
        idx = {s: k for k, s in enumerate(self.slots)}
        use = [e for e in self.inactive if idx[e[0]] >= t0 - 3 and idx[e[1]] >= t0 - 3]
        if not use:
            return ii, jj, target, weight
        ii2 = torch.tensor([idx[a] for a, _ in use])
        jj2 = torch.tensor([idx[b] for _, b in use])
        t2 = torch.stack([self.inactive[e][0] for e in use])
        w2 = torch.stack([self.inactive[e][1] for e in use])
        return (torch.cat([ii, ii2]), torch.cat([jj, jj2]), torch.cat([target, t2]), torch.cat([weight, w2]))

    def update(self, n: int, t0: int, t1: int, opts: BAOptions, use_dso: bool = False) -> BAInfo | None:
        """``n`` updates: operator step on the active edges, then DBA over poses [t0, t1); on odd
        updates, when priors exist, the DSO step eq. (3) first (§ 3.3), instead of the DBA when
        ``DSOConfig.alternate`` (the paper's schedule)."""
        info = None
        if not self.edges:
            return None
        t0 = max(1, t0)
        for it in range(n):
            ii, jj, target, weight, eta = self.operator_step()
            ii, jj, target, weight = self.measurements(t0, ii, jj, target, weight)
            if opts.outlier_dof > 0:
                weight = self.rigidity_weighted(ii, jj, target, weight, opts)
            damp = eta if eta is not None else opts.disp_damping
            if eta is not None and eta.shape[0] != self.K:
                damp = opts.disp_damping
            dso_ran = (use_dso and self.prior is not None and not (self.dso_cfg or DSOConfig()).depth_only
                       and self.stats.iterations % 2 == 1
                       and self.dso_update(ii, jj, target, weight, opts, damp))
            if not dso_ran or not (self.dso_cfg or DSOConfig()).alternate:
                self.poses, self.disps, info = dense_ba(
                    self.poses, self.disps, self.intr, target, weight, ii, jj, t0, t1, opts, eta=damp)
                self.stats.last = info
            self.stats.iterations += 1
        return info if info is not None else self.stats.last

    def refine_depths(self, n: int, opts: BAOptions) -> int:
        """``n`` DSO steps (eq. 3, poses fixed) over all keyframes on the active edges' last
        measurements, the layer's only effect with ``DSOConfig.depth_only``; returns the steps that ran (0 without a prior or
        when the fits turned the layer off for the sequence)."""
        ran = 0
        if self.prior is None or not self.edges:
            return ran
        # the poses no longer move, so the edges' last measurements stand (no flow re-estimated)
        if any(e not in self.last_meas for e in self.edges):
            self.operator_step()
        ii, jj = self.edge_positions(self.edges)
        target = torch.stack([self.last_meas[e][0] for e in self.edges])
        weight = torch.stack([self.last_meas[e][1] for e in self.edges])
        off = torch.zeros(self.K, dtype=torch.bool)
        for _ in range(n):
            w = self.rigidity_weighted(ii, jj, target, weight, opts) if opts.outlier_dof > 0 else weight
            if not self.dso_update(ii, jj, target, w, opts, opts.disp_damping):
                break
            # the flow-only disparity update that the coupled schedule runs between DSO steps (the
            # DBA update, here with the poses fixed): without it the depths drift to the prior's shape
            self.disps, _, _ = dso_step(self.poses, self.disps, self.intr, target, w, ii, jj, self.prior,
                                        self.theta, self.gamma, off[:, None, None].expand_as(self.disps), off,
                                        self.dso_cfg or DSOConfig(), opts, eta=opts.disp_damping)
            ran += 1
        return ran

    def rigidity_weighted(self, ii, jj, target, weight, opts: BAOptions) -> torch.Tensor:
        """``weight`` times the Student-t weight of each cell's residual against the current rigid
        reprojection (:func:`.ba.student_t_weights`; invalid reprojections keep their weight)."""
        coords, valid = projective_transform(self.poses, self.disps, self.intr, ii, jj)
        r = torch.where(valid[..., None], target - coords, torch.zeros_like(target))
        t = student_t_weights(r, weight[..., 0] * valid, opts.outlier_dof, opts.outlier_min_scale)
        return weight * t[..., None]

    # --- DSO -----------------------------------------------------------------------------
    def consistency(self) -> torch.Tensor:
        cfg = self.dso_cfg or DSOConfig()
        return multiview_consistency(self.poses, self.disps, self.intr, cfg.eta, cfg.visible_num,
                                     cfg.neighbours, cfg.max_depth_ratio)

    def dso_update(self, ii, jj, target, weight, opts: BAOptions, damp) -> bool:
        """The DSO step (eq. 3) with the prior weighted by how well it fits (dso.py); keyframes
        without a good fit are (re)fitted first. False when the layer is off for the sequence
        (the caller runs DBA instead)."""
        cfg = self.dso_cfg or DSOConfig()
        if self.dso_off:
            return False
        cons = self.consistency()
        new = ~torch.isfinite(self.theta)
        if bool(new.any()):
            th, ga, _, bad = align_scale_shift(self.prior, self.disps, cons, mono_thres=cfg.mono_thres,
                                               min_valid=cfg.min_valid, iters=cfg.fit_iters)
            spread = fit_spread(self.prior, self.disps, cons, th, ga)
            kw = keyframe_weight(spread, cfg)
            bad = bad | (kw < cfg.min_keyframe_weight)
            for k in torch.nonzero(new).flatten().tolist():
                self.dso_fit[self.slots[k]] = (float(kw[k]), float(spread[k]), bool(bad[k]))
            fits = [self.dso_fit[s] for s in self.slots if s in self.dso_fit]
            if (len(fits) >= cfg.sequence_min_fits
                    and sum(f[2] for f in fits) > cfg.sequence_bad_fraction * len(fits)):
                self.dso_off = True
                self.theta = torch.full_like(self.theta, float("nan"))
                self.dso_good = torch.zeros_like(self.dso_good)
                return False
            self.theta = torch.where(new, th, self.theta)
            self.gamma = torch.where(new, ga, self.gamma)
            self.dso_good = torch.where(new, ~bad, self.dso_good)
        active = self.dso_good & torch.isfinite(self.theta)
        fit = [self.dso_fit.get(s, (0.0, float("inf"), True)) for s in self.slots]
        kw = torch.tensor([f[0] for f in fit], dtype=torch.float64)
        spread = torch.tensor([f[1] for f in fit], dtype=torch.float64)
        pw = prior_weights(self.prior, self.disps, self.theta, self.gamma, cons, spread, kw, cfg)
        eta = damp if isinstance(damp, float) else 1e-3
        self.disps, self.theta, self.gamma = dso_step(
            self.poses, self.disps, self.intr, target, weight, ii, jj, self.prior,
            self.theta, self.gamma, cons, active, cfg, opts, eta=eta, prior_weight=pw)
        self.theta = torch.where(active, self.theta, torch.full_like(self.theta, float("nan")))
        return True
