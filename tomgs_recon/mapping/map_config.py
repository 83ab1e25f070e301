"""Mapper parameters (:class:`MapConfig`), documented field by field; the loop is in :mod:`.mapper`."""
from __future__ import annotations

from dataclasses import dataclass, field

from tomgs_recon.mapping.appearance import AppearanceConfig
from tomgs_recon.mapping.losses import LossWeights
from tomgs_recon.mapping.strategy import StrategyConfig


@dataclass
class MapConfig:
    """Mapper parameters. Paper/MonoGS/Splat-SLAM values are GPU-scale; the CPU defaults are scaled
    so that a 240-frame 320x256 sequence maps in <= 10 min on 2 cores (the scaling is stated)."""

    backend: str = "auto"
    """rasterizer backend: auto | cpu | torch | gsplat"""
    init_iterations: int = 200
    """first keyframe (MonoGS 1050 at initialisation; ~1/5)"""
    iters_per_keyframe: int = 30
    """per new keyframe (Splat-SLAM mapping_itr_num 60, MonoGS 150; 1/2), at 1/coarse_factor resolution"""
    final_coarse_per_view: float = 40.0
    """refinement iterations at 1/coarse_factor per mapping view (tracker keyframes and support views),
    before the full-size ones: each costs ~0.45 of a full-size one, and the map alone gains about as much
    from it (bench/RESULTS.md, mapping speed)"""
    final_coarse_iterations: int = 1500
    """cap on the coarse refinement (0 = none)"""
    final_per_view: float = 14.0
    """full-size refinement iterations per mapping view (0 = the cap; 30 coarse + 7 full-size per view cost
    28 % less map CPU on the sample at equal quality but lost 1.4 dB of the map alone on the 120-frame
    bench, with budget_kept_views: bench/RESULTS.md, mapping speed)"""
    final_iterations: int = 400
    """cap on the full-size refinement over all keyframes (MonoGS/Splat-SLAM 26000)"""
    budget_kept_views: bool = False
    """the refinement budgets count the mapping views kept, so a redundant keyframe the keyframe test drops
    buys no refinement iterations (False: every mapping input counts; with dense keyframes the extra
    iterations are what the map alone gains from)"""
    plateau_window: int = 50
    """fewest iterations per window of the refinement's convergence test"""
    plateau_epochs: float = 3.0
    """... and the window in epochs (one iteration per mapping view; mapping/schedule.epoch_window)"""
    plateau_tol: float = 0.01
    """end a refinement part when its held-in map-alone L1 (each view's latest, averaged over the views) fell
    by less than this fraction from one window to the next (mapping/schedule.py; 0 = run the whole budget)"""
    plateau_anneal: bool = True
    """a refinement part that ends early also shortens the means' learning-rate decay, so it still ends at
    its final rate"""
    final_fit_mix: float = 0.0
    """refinement views: this fraction of the sampling in proportion to each view's latest map-alone L1, the
    rest uniform (fitted views get fewer iterations; 0 = uniform)"""
    kf_plateau_tol: float = 0.0
    """end a keyframe's iterations early when the newest view's L1 fell by less than this fraction from one
    window of kf_plateau_window iterations to the next (0 = always iters_per_keyframe; off: densification
    runs every densify_every iterations, so fewer iterations also densify less)"""
    kf_plateau_window: int = 5
    """iterations per window of the per-keyframe test"""
    kf_min_iterations: int = 10
    """iterations of a new keyframe before its test may end them"""
    window_size: int = 8
    """MonoGS mono window 8 (Splat-SLAM 10)"""
    views_per_iter: int = 2
    """window views per iteration, newest always (MonoGS: whole window)"""
    random_past: int = 1
    """random older keyframes per iteration (MonoGS 2; with dense keyframes it keeps older parts of the map
    fitted: bench/RESULTS.md, mapping speed)"""
    covis_filter: bool = True
    """drop redundant tracker keyframes with MonoGS's keyframe test"""
    kf_overlap: float = 0.95
    """IoU threshold (Splat-SLAM kf_overlap 0.95; MonoGS mono 0.9)"""
    kf_translation: float = 0.04
    """× median depth (Splat-SLAM 0.04; MonoGS mono 0.08)"""
    kf_min_translation: float = 0.02
    """× median depth (Splat-SLAM 0.02; MonoGS mono 0.05)"""
    kf_cutoff: float = 0.3
    """window overlap-coefficient cutoff (MonoGS TUM 0.3)"""
    spawn_downsample_first: int = 16
    """keep 1/16 of pixels on the first keyframe (Splat-SLAM 16)"""
    spawn_downsample: int = 32
    """... 1/32 afterwards (Splat-SLAM pcd_downsample 32)"""
    spawn_uncovered_only: bool = True
    """spawn only where the map is transparent or off in depth"""
    spawn_alpha: float = 0.95
    """'covered' = rendered alpha above this ..."""
    spawn_depth_tol: float = 0.1
    """... and |rendered − proxy| depth below this fraction"""
    densify_every: int = 100
    """AbsGS densify/prune interval 100 (MonoGS 150)"""
    densify_from: int = 50
    """first densify after this many iterations"""
    final_densify_fraction: float = 0.0
    """densify/prune during this first part of the refinement (MonoGS's colour refinement does not densify;
    bench/RESULTS.md, parameter notes)"""
    coarse_factor: int = 2
    """>1: the per-keyframe iterations and the coarse refinement render at 1/f resolution (images
    INTER_AREA, proxy depth nearest; bench/RESULTS.md, parameter notes)"""
    visibility_depth_tol: float = 0.1
    """occlusion test for visible sets: z <= depth·(1 + tol)"""
    lr_means: float = 1.6e-4
    """× extent, decays ×0.01 (graphdeco/MonoGS 1.6e-4 -> 1.6e-6)"""
    lr_log_scales: float = 5e-3
    """graphdeco/gsplat 5e-3 (MonoGS 0.006)"""
    lr_opacity: float = 0.05
    """graphdeco/MonoGS 0.05"""
    lr_quats: float = 1e-3
    """graphdeco/MonoGS 1e-3"""
    lr_gray: float = 5e-3
    """f_dc 0.0025 in SH units ≈ 7e-4 in gray; ×7 for short schedules (larger rates fit each view's noise;
    bench/RESULTS.md, parameter notes)"""
    torch_threads: int = 1
    """torch intra-op threads while mapping (0 = leave as is): the tensors are small and the numba kernels
    bring their own threads; torch's OpenMP pool spinning beside them on 2 cores slows both
    (bench/RESULTS.md, parameter notes)"""
    bg: float = 0.0
    """background gray"""
    seed: int = 0
    """random seed of view sampling and spawning"""
    loss: LossWeights = field(default_factory=LossWeights)
    """weights of the loss (eq. 11)"""
    densification: str = "tomgs"
    """densification strategy: tomgs (AbsGS + MonoGS, mapping/strategy.py) | gsplat-default | gsplat-mcmc
    (gsplat's own strategies, mapping/strategy_gsplat.py; the mcmc one needs CUDA)"""
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    """densification and pruning (AbsGS / MonoGS values)"""
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    """per-keyframe gain/bias fields for the frames' own tone mapping (mapping/appearance.py; not in TOM-GS)"""
    checkpoint_every_keyframes: int = 5
    """checkpoint cadence while mapping"""
    checkpoint_every_iters: int = 300
    """... and during refinement"""
