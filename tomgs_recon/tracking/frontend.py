"""TIO frontend (DROID-SLAM ``droid_frontend.py`` / ``motion_filter.py`` semantics, docs/odometry.md §2.5).

For every non-frozen frame: motion filter (mean flow to the last keyframe, grid pixels); a frame
whose motion exceeds ``filter_thresh`` becomes a keyframe, initialised by the damped linear motion
model and the previous keyframe's median disparity (or its map carried to that pose,
``warp_disparity``), linked both ways to its ``radius + 1``
previous keyframes. Edges leaving the window go to the inactive store. After ``iters1`` updates the
redundancy test removes keyframe t1-2 when it is closer than ``keyframe_thresh`` to t1-3 (2021
rule), otherwise ``iters2`` more updates run. Divergence is detected after every keyframe and
handled by local re-initialisation: the candidate is retried from the sparse-feature pose
(:mod:`.features`), from a pose fitted to the motion filter's own flow, then from the previous
pose. A candidate that shares too few descriptor matches with the newest keyframe is refused
outright (a covered lens, a frame of noise) unless enough of its matches lie where the motion
filter's dense flow takes them (a close, weakly textured wall gives few matches, all real).
After ``restart_after`` consecutive failed candidates the map may restart in a new segment
(:meth:`Frontend._restart`; see :class:`FailureConfig`); the new segment's first keyframes try
to relocalise against the earlier ones (:meth:`Frontend._link`), and a segment that never links
stays a component of its own.
Every lost range is reported.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp, se3_inv, se3_log
from tomgs_recon.tracking import features as ft
from tomgs_recon.tracking.ba import BAOptions, motion_only_ba
from tomgs_recon.tracking import motion_start as ms
from tomgs_recon.tracking.graph import FactorGraph, GraphState
from tomgs_recon.tracking.projective import frame_distance, projective_transform, warp_disparity
from tomgs_recon.tracking.two_view import TwoViewConfig, essential_pose


@dataclass
class FrontendConfig:
    """Frontend parameters; thresholds in 1/8-grid pixels (docs/odometry.md §2.5)."""

    filter_thresh: float = 2.4
    """motion filter: new keyframe above this mean flow (DROID demo 2.4)"""
    keyframe_thresh: float = 4.0
    """redundancy: remove t1-2 if d(t1-3, t1-2) below (DROID demo 4.0)"""
    warmup: int = 8
    """keyframes before the window starts moving (DROID demo 8)"""
    window: int = 25
    """frontend_window: poses optimised / edges kept active (DROID 25)"""
    radius: int = 2
    """link each new keyframe both ways to radius + 1 previous (DROID 2)"""
    beta: float = 0.3
    """frame distance mix full / translation-only flow (DROID 0.3)"""
    iters1: int = 3
    """updates after adding a keyframe (DROID 2025: 3; 2021: 4)"""
    iters2: int = 2
    """updates after the redundancy test (DROID: 2)"""
    init_iters: int = 8
    """updates at initialisation (DROID: 8)"""
    motion_damping: float = 0.5
    """damped constant-velocity initialisation (DROID eval scripts 0.5)"""
    flow_init: bool = True
    """when the motion-model guess of a new keyframe fails, retry from a pose fitted to the motion filter's
    flow (operators that keep it; project addition) before the previous pose; as the first guess it was
    worse (bench/RESULTS.md, parameter notes)"""
    flow_init_iters: int = 8
    """Gauss-Newton iterations of that fit"""
    reference_grid_width: int = 64
    """thresholds are for DROID's 512-px-wide input (64 grid columns); they scale by w /
    reference_grid_width (0 disables scaling)"""
    max_interval: int = 12
    """frames: a frame this far after the last keyframe is a keyframe candidate whatever its mean flow (0 =
    DROID: flow decides alone; the redundancy test below may still remove it): forward motion keeps the mean
    flow small near the focus of expansion (bench/RESULTS.md, parameter notes)"""
    warp_disparity: bool = False
    """a new keyframe starts from the newest keyframe's disparity carried to its pose guess (projective.
    warp_disparity) instead of that map's median everywhere. Off: in the corridor pans it removed the
    rotation shortfall of one turn but the scale drifted in others (bench/track_hard.py --variants "warp start";
    project measurement, mean over 3 seeds worse)"""
    warp_fill: str = "median"
    """cells of a new keyframe that the carried map does not reach: 'median' of the reached cells | 'nearest'
    reached cell (which spread a close wall's disparity over a corridor entering the view: corridor pan seed 0
    5.94 % against 1.35 %; project measurement)"""
    rotation_start: bool = False
    """first guess of a new keyframe: rotation fitted to the motion filter's flow, centre held (motion_start)"""
    hold_centre: int = 0
    """a new keyframe's camera centre is put back after each of its first this many updates (motion_start)"""
    depth_first: int = 0
    """updates of the disparities alone (poses fixed) before a new keyframe's first pose update"""
    final_keyframe: bool = True
    """the last informative frame becomes a keyframe candidate whatever its motion (project addition):
    frames after the last keyframe otherwise have a keyframe on one side only, and the filler extrapolates
    them"""
    ba: BAOptions = field(default_factory=BAOptions)
    """solver of each frontend update (DROID frontend values)"""
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    """essential-matrix start of each segment's second keyframe (project addition, two_view.py)"""
    features: ft.FeatureConfig = field(default_factory=ft.FeatureConfig)
    """sparse-feature pose seeds and relocalisation (features.py, project addition)"""
    feature_seed: bool = True
    """a failed motion-model guess is retried from the feature pose"""
    link_keyframes: int = 6
    """a new segment tries to relocalise its first this many keyframes against the earlier ones (0 = never:
    segments stay apart)"""
    link_candidates: int = 30
    """earlier keyframes matched per try (the last 10 before the loss plus evenly spread others)"""
    link_iters: int = 4
    """updates of the new segment against the linked keyframe"""
    verify_ratio: float = 0.1
    """a new keyframe needs this fraction of the recent keyframes' median count of descriptor matches with
    their predecessor (and verify_min_matches): dense flow accepted frames of a covered lens (sensor noise,
    4-10 matches against 70-160 for the scene at 160x128; a box crossing 40 % of the view: 12-22; project
    measurement). 0 = no check"""
    verify_min_matches: int = 10
    """a new keyframe needs at least this many descriptor matches (with verify_ratio)"""
    verify_flow_matches: int = 10
    """a candidate short of that count is still verified when this many of its descriptor matches (ratio
    test features.ratio) lie where the motion filter's dense flow takes them: a textured wall a metre away
    gives 7-35 matches by count (a covered lens 1-10) but 20-50 along the flow for a 3-4 degree step (a
    covered lens 0-3; project measurement, features.count_along_flow). 0 = off"""
    verify_flow_px: float = 6.0
    """pixels at the working size: how close to the dense flow's end point a match must lie"""


@dataclass
class FailureConfig:
    """Divergence detection (project values)."""

    max_rms: float = 2.0
    """grid px: confidence-weighted residual RMS above -> divergence"""
    min_conf_fraction: float = 0.05
    """fraction of grid cells of the new keyframe's edges with weight > 0.1"""
    max_scale_change: float = 5.0
    """median-disparity ratio of new vs previous keyframe beyond -> collapse"""
    max_failed_fraction: float = 0.25
    """more frames in failed ranges than this -> TrackingFailure"""
    restart_after: int = 3
    """consecutive failed keyframe candidates before a new segment may start (see Frontend._restart; 0 =
    never restart)"""
    restart_min_texture: float = 0.5
    """a restart frame needs this fraction of the keyframes' median texture_score (simulated scenes
    0.43-0.62, a smooth warm occluder 0.04-0.05: project measurement)"""


@dataclass
class FrontendResult:
    failures: list = field(default_factory=list)
    """[(first_frame, last_frame, reason)]"""
    restarts: list = field(default_factory=list)
    """frames where a new segment was started"""
    two_view: list = field(default_factory=list)
    """second keyframes started from the essential matrix"""
    feature_seeds: list = field(default_factory=list)
    """keyframes whose accepted start was the feature pose"""
    links: list = field(default_factory=list)
    """relocalisations: dict(frame, to_frame, inliers, scale)"""


def texture_score(image: np.ndarray, grad_ref: float = 3.0, sigma: float = 2.0) -> float:
    """Mean of g^2 / (g^2 + grad_ref^2) over the frame, g the gradient magnitude (gray levels per
    px) after a Gaussian blur of ``sigma``: the fraction of pixels textured enough for flow."""
    from tomgs_recon.tracking.flow_operator import DenseFlow
    g2 = DenseFlow.gradient_magnitude(image, sigma) ** 2
    return float((g2 / (g2 + grad_ref ** 2)).mean())


def _median_disp(d: torch.Tensor) -> float:
    return float(d.reshape(-1).median())


class Frontend:
    def __init__(self, graph: FactorGraph, cfg: FrontendConfig, fail: FailureConfig):
        self.g = graph
        self.cfg = cfg
        self.fail = fail
        self.initialized = False
        self.segment_start = 0          # position of the current segment's anchor keyframe
        self.failed_in_row = 0          # consecutive failed keyframe candidates
        self.pending = None             # (frame, image, prior, pose) of a restart anchor
        self.kf_texture: list[float] = []  # texture_score of accepted keyframes (reference)
        self.images: dict[int, np.ndarray] = {}   # slot -> tracking image (features on demand)
        self._feats: dict[int, ft.Features] = {}
        self.segment_of: dict[int, int] = {}      # slot -> segment id
        self.segment_id = 0
        self.parent: dict[int, int] = {}          # segment -> segment it was linked to
        self.K_px = ft.grid_to_pixel_intrinsics(graph.intr.tolist())
        self.match_counts: list[int] = []         # matches of accepted keyframes with their predecessor
        self._cand_feats: tuple[int, ft.Features] | None = None   # (frame, features) of the candidate
        self.result = FrontendResult()
        self._hold: tuple[int, torch.Tensor | None] = (0, None)   # updates left with the centre held, centre
        self.s = graph.w / cfg.reference_grid_width if cfg.reference_grid_width else 1.0

    # --- helpers -------------------------------------------------------------------------
    def _motion_model(self) -> torch.Tensor:
        P = self.g.poses
        if P.shape[0] < 2 or self.cfg.motion_damping <= 0 or P.shape[0] - 2 < self.segment_start:
            return P[-1].clone()
        vel = se3_log(P[-1] @ se3_inv(P[-2]))
        return se3_exp(self.cfg.motion_damping * vel) @ P[-1]

    def _init_disp(self, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Start disparity of a new keyframe at ``pose``: the newest keyframe's map carried into
        it (``warp_disparity``) or, without a pose or overlap, that map's median everywhere."""
        d = self.g.disps[-1]
        if pose is not None and self.cfg.warp_disparity:
            warped = warp_disparity(self.g.poses[-1], d, pose, self.g.intr, fill=self.cfg.warp_fill)
            if warped is not None:
                return warped
        return torch.full_like(d, _median_disp(d))

    def _link_new(self) -> None:
        k = self.g.K - 1
        pairs = []
        for o in range(1, self.cfg.radius + 2):
            if k - o >= self.segment_start:
                pairs += [(k, k - o), (k - o, k)]
        self.g.add_edges(pairs)

    def _check(self, info, new_pos: int) -> str | None:
        """Divergence reason for the newest keyframe, or None when healthy."""
        g = self.g
        if info is None:
            return None
        if not np.isfinite(info.rms_after) or not bool(torch.isfinite(g.poses).all()):
            return "non-finite state"
        if info.rms_after > self.fail.max_rms:
            return f"residual rms {info.rms_after:.2f} grid px"
        new_slot = g.slots[new_pos]
        ws = [g.last_meas[e][1] for e in g.edges if new_slot in e and e in g.last_meas]
        if ws:
            frac = float((torch.stack(ws)[..., 0] > 0.1).double().mean())
            if frac < self.fail.min_conf_fraction:
                return f"only {100 * frac:.1f}% confident pixels"
        if new_pos >= 1:
            r = _median_disp(g.disps[new_pos]) / max(_median_disp(g.disps[new_pos - 1]), 1e-9)
            if not (1.0 / self.fail.max_scale_change < r < self.fail.max_scale_change):
                return f"scale collapse (disparity ratio {r:.2f})"
        return None

    # --- main entry ----------------------------------------------------------------------
    def add_frame(self, t: int, image: np.ndarray, prior: torch.Tensor | None) -> bool:
        """Feed frame ``t``; returns True when it became a keyframe."""
        g = self.g
        if g.K == 0:
            disp = torch.ones(g.h, g.w, dtype=torch.float64)
            g.add_keyframe(t, image, torch.eye(4, dtype=torch.float64), disp, prior)
            self._register(g.slots[-1], image)
            self.kf_texture.append(texture_score(image))
            return True
        res = self._candidate(t, image, prior)
        if res != "fail":
            if res == "ok":
                self.failed_in_row, self.pending = 0, None
                self.kf_texture.append(texture_score(image))
                self._register(g.slots[-1], image)
                self._maybe_link()
            return res == "ok"
        self.failed_in_row += 1
        if not self.fail.restart_after or self.failed_in_row < self.fail.restart_after:
            return False
        # restart anchors and their first neighbours must look like the scene, not like an
        # occluder (a hand, a wall in front of the lens): enough texture for their own flow
        tex = texture_score(image)
        if tex < self.fail.restart_min_texture * float(np.median(self.kf_texture[-10:])):
            return False
        if self.pending is not None and self._restart(t, image, prior):
            self.kf_texture.append(tex)
            self._maybe_link()
            return True
        self.pending = (t, image, prior, self._motion_model())
        return False

    def finish(self, t: int, image: np.ndarray, prior: torch.Tensor | None) -> bool:
        """End of the sequence: offer its last informative frame ``t`` as a keyframe (motion filter
        bypassed, divergence checks as usual) when ``final_keyframe`` is set and ``t`` is not one,
        also as the second keyframe of a clip whose motion never passed the filter (short or slow
        clips would otherwise have one keyframe and no poses). Returns True when it became a keyframe. A rejected candidate is not a lost range: the state
        is restored and the frames after the last keyframe are left to the filler, as without it."""
        g = self.g
        if not self.cfg.final_keyframe or g.K < 1 or t <= g.frames[-1] or self.pending is not None:
            return False
        n_fail = len(self.result.failures)
        ok = self._candidate(t, image, prior, force=True) == "ok"
        del self.result.failures[n_fail:]
        if ok:
            self._register(g.slots[-1], image)
        return ok

    def _candidate(self, t: int, image: np.ndarray, prior, force: bool = False) -> str:
        """Motion filter, then up to three tries to make ``t`` the newest keyframe of the current
        segment: "skip" (too little motion, unless ``force``), "ok", or "fail" (state restored,
        failure range recorded)."""
        g = self.g
        cfg = self.cfg
        motion = g.op.frame_motion(g.slots[-1], image)
        long_gap = cfg.max_interval > 0 and t - g.frames[-1] >= cfg.max_interval
        if motion < cfg.filter_thresh * self.s and not force and not long_gap:
            return "skip"
        n_match, reason = self._verify(t, image)
        if reason is not None:      # the image itself does not match: no start can help
            self.result.failures.append((int(g.frames[-1]), int(t), reason))
            return "fail"
        saved = self._snapshot()
        motion_pose = self._motion_model()
        if g.K - self.segment_start == 1 and self._two_view_start(t, image, prior, saved):
            self._count(n_match)
            return "ok"
        # the feature pose follows the motion model: when dense flow from the constant-velocity
        # guess collapsed (fast pan, gap, moving object), descriptor matches do not need a guess
        if cfg.rotation_start:
            motion_pose = ms.flow_rotation(g, motion_pose, self.fail.min_conf_fraction, cfg.ba, cfg.flow_init_iters)
        guesses = [lambda: motion_pose,
                   lambda: self._feature_pose(t, image, motion_pose) if cfg.feature_seed else None,
                   lambda: self._flow_pose(motion_pose) if cfg.flow_init else None,
                   lambda: g.poses[-1].clone()]
        reason = None
        tries = 0
        for n, guess in enumerate(guesses):
            pose = guess()      # evaluated lazily, after the state of a failed try is restored
            if pose is None:
                continue
            # first try as DROID; later ones are local re-initialisations with more iterations
            g.add_keyframe(t, image, pose, self._init_disp(pose), prior)
            reason = self._process_new(extra_iters=cfg.init_iters if tries else 0)
            tries += 1
            if reason is None:
                if n == 1:
                    self.result.feature_seeds.append(int(t))
                self._count(n_match)
                return "ok"
            self._restore(saved)
        self.result.failures.append((int(g.frames[-1]), int(t), reason))
        return "fail"

    def _restart(self, t: int, image: np.ndarray, prior) -> bool:
        """Try to start a new segment from the pending anchor frame and frame ``t``.

        After ``restart_after`` consecutive failed candidates the next failed frame becomes the
        pending anchor; every later frame that the lost map still rejects is tried against it.
        The anchor becomes a keyframe without edges to the lost map, held fixed (like the first
        keyframe) at the motion-model pose with the last keyframe's median disparity, and ``t``
        its first neighbour; if that fails, ``t`` becomes the new pending anchor. Poses in a new
        segment are consistent among themselves; until :meth:`_link` relocalises it against the
        earlier keyframes, its offset and scale are only the motion model's, so it is a component
        of its own (reported as a failure range and in ``result.restarts``)."""
        g = self.g
        saved = self._snapshot()
        ta, img_a, prior_a, pose_a = self.pending
        g.add_keyframe(ta, img_a, pose_a, self._init_disp(), prior_a)
        self.images[g.slots[-1]] = img_a        # verification of t matches against the anchor
        self.segment_start, self.initialized = g.K - 1, False
        if self._candidate(t, image, prior, force=True) == "ok":
            self.result.restarts.append(int(ta))
            self.failed_in_row, self.pending = 0, None
            self.segment_id += 1
            self._register(g.slots[-2], img_a)
            self._register(g.slots[-1], image)
            return True
        self._restore(saved)
        self.result.failures.pop()      # t's failure against the lost map is already recorded
        return False

    def _two_view_start(self, t, image, prior, saved) -> bool:
        """Second keyframe of a segment started from the essential-matrix pose and triangulated
        disparities (:mod:`.two_view`) of the motion filter's flow from the anchor. False (state
        restored; the usual guesses follow) when no trustworthy estimate exists or the BA from it
        fails the divergence checks. Choosing between this start and the motion model by their
        final BA residual picked the motion model in the corridor case it is meant for (the flow
        re-estimated from each start agrees with that start), so it is not compared."""
        g = self.g
        cfg = self.cfg.two_view
        if not cfg.enabled:
            return False
        m = g.op.motion_target(g.h, g.w)
        if m is None:
            return False
        anchor = g.poses[-1]
        est = essential_pose(m[0].numpy(), m[1].numpy(), tuple(float(v) for v in g.intr),
                             1.0 / max(_median_disp(g.disps[-1]), 1e-9), cfg)
        if est is None:
            return False
        T_21, disp_anchor, disp_new, _ = est
        g.set_disparity(g.K - 1, torch.from_numpy(disp_anchor))   # triangulated, replacing the constant start
        g.add_keyframe(t, image, torch.from_numpy(T_21) @ anchor, torch.from_numpy(disp_new), prior)
        if self._process_new() is None:
            self.result.two_view.append(int(t))
            return True
        self._restore(saved)
        return False

    # --- sparse features: pose seeds and relocalisation ------------------------------------
    def _register(self, slot: int, image: np.ndarray) -> None:
        # slots are never reused: the image and features of a keyframe the graph removed again
        # (redundant, a rolled-back try or restart anchor) are never read again
        live = set(self.g.slots)
        for d in (self.images, self._feats):
            for s in [s for s in d if s not in live]:
                del d[s]
        self.images[slot] = image
        self.segment_of[slot] = self.segment_id
        if self._cand_feats is not None and self._cand_feats[1] is not None and slot not in self._feats \
                and self.g.frames[self.g.slots.index(slot)] == self._cand_feats[0]:
            self._feats[slot] = self._cand_feats[1]

    def _features(self, slot: int) -> ft.Features:
        if slot not in self._feats:
            self._feats[slot] = ft.detect(self.images[slot], self.cfg.features, self.g.mask)
        return self._feats[slot]

    def _frame_features(self, t: int, image: np.ndarray) -> ft.Features:
        if self._cand_feats is None or self._cand_feats[0] != t:
            self._cand_feats = (t, ft.detect(image, self.cfg.features, self.g.mask))
        return self._cand_feats[1]

    def _count(self, n: int | None) -> None:
        """Keep an accepted keyframe's match count as reference unless it is weak itself (below
        half the reference): weak keyframes would lower the bar for the next ones."""
        if n is not None and (not self.match_counts or n >= 0.5 * float(np.median(self.match_counts[-20:]))):
            self.match_counts.append(n)

    def _verify(self, t: int, image: np.ndarray) -> tuple[int | None, str | None]:
        """``(matches, reason)``: descriptor matches of candidate ``t`` with the newest keyframe,
        and the divergence reason when they are too few (see ``verify_ratio``), else None."""
        g = self.g
        fcfg = self.cfg.features
        if not self.cfg.verify_ratio or not fcfg.enabled or g.slots[-1] not in self.images:
            return None, None
        fa, fb = self._features(g.slots[-1]), self._frame_features(t, image)
        ia, ib = ft.match(fa, fb, fcfg, fcfg.count_ratio)
        n = ft.count_consistent(fa.pts[ia], fb.pts[ib], self.K_px, fcfg, few=3 * self.cfg.verify_min_matches)
        recent = self.match_counts[-20:]
        floor = self.cfg.verify_min_matches
        need = max(floor, self.cfg.verify_ratio * float(np.median(recent))) if recent else floor
        if n >= need:
            return n, None
        # few matches by count: a close, weakly textured view or a covered lens; only real
        # matches agree with the dense flow measured independently of them (features.count_along_flow)
        m = g.op.motion_target(g.h, g.w) if self.cfg.verify_flow_matches else None
        if m is None:
            return n, f"no verified feature matches ({n} < {need:.0f})"
        ja, jb = ft.match(fa, fb, fcfg)
        n_flow = ft.count_along_flow(fa.pts[ja], fb.pts[jb], m[0].numpy(), m[1].numpy(), self.cfg.verify_flow_px)
        if n_flow >= self.cfg.verify_flow_matches:
            return n, None
        return n, (f"no verified feature matches ({n} < {need:.0f}; {n_flow} along the dense flow "
                   f"< {self.cfg.verify_flow_matches})")

    def root(self, segment: int) -> int:
        """The segment that ``segment`` was (transitively) linked to; itself when unlinked."""
        while segment in self.parent:
            segment = self.parent[segment]
        return segment

    def components(self) -> list[int]:
        """Component id (root segment) of every keyframe position."""
        return [self.root(self.segment_of.get(sl, 0)) for sl in self.g.slots]

    def _feature_pose(self, t: int, image: np.ndarray, motion_pose: torch.Tensor) -> torch.Tensor | None:
        """Pose of the candidate from feature matches with the newest keyframe
        (:func:`features.relative_pose`: rotation first, the keyframe's depths give the
        translation's length, the motion model's step length when they cannot); None when
        the matches do not verify."""
        g = self.g
        fcfg = self.cfg.features
        if not fcfg.enabled or g.slots[-1] not in self.images:
            return None
        rel = (motion_pose @ se3_inv(g.poses[-1])).numpy()
        est = ft.relative_pose(self._features(g.slots[-1]), self._frame_features(t, image),
                               g.disps[-1].numpy(), self.K_px, fcfg, speed=float(np.linalg.norm(rel[:3, 3])))
        if est is None:
            return None
        return torch.from_numpy(est[0]) @ g.poses[-1]

    def _maybe_link(self) -> None:
        """While the current segment is young and unlinked, try to relocalise its newest keyframe."""
        g = self.g
        seg = self.segment_id
        if (seg == 0 or seg in self.parent or not self.cfg.link_keyframes or not self.cfg.features.enabled
                or g.K - self.segment_start > self.cfg.link_keyframes):
            return
        self._link(g.K - 1)

    def _link(self, k: int) -> bool:
        """Relocalise keyframe position ``k`` of the current segment against the earlier
        keyframes: feature matches lifted to 3-D with the earlier keyframe's depths, PnP RANSAC,
        the similarity between the two segments (:func:`features.sim3_between`). On success the
        whole segment is moved into the earlier world and gauge, an edge pair joins ``k`` and the
        matched keyframe, ``link_iters`` updates refine the segment against it, and the segment
        joins that component; a diverging refinement undoes everything."""
        g = self.g
        fcfg = self.cfg.features
        lo = self.segment_start
        if lo == 0 or g.slots[k] not in self.images:
            return False
        last = list(range(max(0, lo - 10), lo))
        rest = [p for p in range(0, max(0, lo - 10))]
        n_more = max(0, self.cfg.link_candidates - len(last))
        if len(rest) > n_more:
            rest = [rest[int(i)] for i in np.linspace(0, len(rest) - 1, n_more)] if n_more else []
        fb = self._features(g.slots[k])
        if len(fb) < fcfg.min_inliers:
            return False
        best = None
        for p in reversed(rest + last):
            if g.slots[p] not in self.images:
                continue
            fa = self._features(g.slots[p])
            X, ok = ft.lift(fa.pts, g.disps[p].numpy(), self.K_px)
            T_wc_p = se3_inv(g.poses[p]).numpy()
            Xw = X @ T_wc_p[:3, :3].T + T_wc_p[:3, 3]
            r = ft.locate(fa, Xw, ok, fb, self.K_px, fcfg)
            if r is not None and (best is None or r[3].sum() > best[1][3].sum()):
                best = (p, r, Xw)
        if best is None:
            return False
        p, (T_old, ia, ib, inl), Xw = best
        Xn, okn = ft.lift(fb.pts[ib[inl]], g.disps[k].numpy(), self.K_px)
        T_wc_k = se3_inv(g.poses[k]).numpy()
        Xn_w = Xn @ T_wc_k[:3, :3].T + T_wc_k[:3, 3]
        sim = ft.sim3_between(Xw[ia[inl]][okn], Xn_w[okn], T_old, g.poses[k].numpy(), fcfg)
        if sim is None:
            return False
        s, R, t = sim
        saved = self._snapshot()
        g.move_segment(lo, torch.from_numpy(ft.apply_sim3(g.poses[lo:].numpy(), s, R, t)), s)
        g.add_edges([(k, p), (p, k)])
        info = g.update(self.cfg.link_iters, lo, g.K, self.cfg.ba)   # the anchor may move too
        if info is None or not np.isfinite(info.rms_after) or info.rms_after > self.fail.max_rms:
            self._restore(saved)
            return False
        self.parent[self.segment_id] = self.root(self.segment_of[g.slots[p]])
        self.result.links.append({"frame": int(g.frames[k]), "to_frame": int(g.frames[p]),
                                  "inliers": int(inl.sum()), "scale": round(float(s), 4),
                                  "rms": round(float(info.rms_after), 4)})
        return True

    def _flow_pose(self, guess: torch.Tensor) -> torch.Tensor | None:
        """Pose of the candidate frame fitted (motion-only eq. 2 against the last keyframe, its
        pose and disparity fixed) to the motion filter's own measurement, starting from ``guess``;
        None when the operator keeps no such measurement or the fit is not healthy. Unlike the
        constant-velocity model it follows sudden accelerations, dropped frames and gaps."""
        g = self.g
        m = g.op.motion_target(g.h, g.w)
        if m is None:
            return None
        tgt = m[0].to(torch.float64)[None]
        wgt = m[1].to(torch.float64)[None, ..., None].expand(1, g.h, g.w, 2).contiguous()
        if float((wgt[..., 0] > 0.1).double().mean()) < self.fail.min_conf_fraction:
            return None
        zero = torch.zeros(1, dtype=torch.long)
        pose = motion_only_ba(g.poses[-1:], g.disps[-1:], guess[None], g.intr, tgt, wgt, zero, zero,
                              replace(self.cfg.ba, ba_iters=self.cfg.flow_init_iters))
        if not bool(torch.isfinite(pose).all()):
            return None
        both = torch.cat([g.poses[-1:], pose])
        dd = torch.cat([g.disps[-1:], g.disps[-1:]])
        coords, valid = projective_transform(both, dd, g.intr, zero, zero + 1)
        r = torch.where(valid[..., None], tgt - coords, torch.zeros_like(tgt))
        w = wgt[..., 0] * valid
        rms = float(torch.sqrt((w * (r * r).sum(-1)).sum() / w.sum().clamp_min(1e-12) / 2))
        return pose[0] if rms < self.fail.max_rms else None

    def _process_new(self, extra_iters: int = 0) -> str | None:
        g = self.g
        cfg = self.cfg
        self._link_new()
        k = g.K - 1
        use_dso = g.prior is not None
        if not self.initialized:
            # warmup: optimise everything seen so far (t0 = 1 fixes the first pose)
            n_seg = g.K - self.segment_start
            n = cfg.init_iters if n_seg >= cfg.warmup else cfg.iters1
            self._start_phase()
            info = self._update(n + extra_iters, self.segment_start + 1, use_dso and n_seg >= cfg.warmup)
            if n_seg >= cfg.warmup:
                self.initialized = True
            return self._check(info, k)
        g.retire_edges(g.K - cfg.window)
        t0 = max(self.segment_start + 1, g.K - cfg.window)
        self._start_phase()
        info = self._update(cfg.iters1 + extra_iters, t0, use_dso)
        reason = self._check(info, k)
        if reason is not None:
            return reason
        if g.K - 3 >= self.segment_start:
            a = torch.tensor([g.K - 3])
            b = torch.tensor([g.K - 2])
            d = float(frame_distance(g.poses, g.disps, g.intr, a, b, beta=cfg.beta)[0])
            if d < cfg.keyframe_thresh * self.s:
                g.remove_keyframe(g.K - 2)
                lo = self.segment_start
                g.add_edges([(g.K - 1, g.K - 1 - o) for o in range(1, cfg.radius + 2) if g.K - 1 - o >= lo]
                            + [(g.K - 1 - o, g.K - 1) for o in range(1, cfg.radius + 2) if g.K - 1 - o >= lo])
                return None
        info = self._update(cfg.iters2, t0, use_dso)
        return self._check(info, g.K - 1)

    def _start_phase(self) -> None:
        """Disparity-only updates, then the centre hold of the new keyframe armed (FrontendConfig)."""
        if self.cfg.depth_first:
            self.g.update(self.cfg.depth_first, self.g.K, self.g.K, self.cfg.ba)
        self._hold = (self.cfg.hold_centre, ms.camera_centre(self.g.poses[-1]))

    def _update(self, n: int, t0: int, use_dso: bool):
        info, self._hold = ms.held_updates(self.g, n, t0, self.cfg.ba, use_dso, self._hold)
        return info

    # --- state snapshots for local re-initialisation -----------------------------------------
    def _snapshot(self) -> tuple[GraphState, bool, int]:
        return self.g.snapshot(), self.initialized, self.segment_start

    def _restore(self, saved: tuple[GraphState, bool, int]) -> None:
        state, self.initialized, self.segment_start = saved
        self.g.restore(state)
