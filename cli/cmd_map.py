"""`tomgs map` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.map import MapConfig, MapStageConfig

_D = MapStageConfig()


def _two_point(text: str | None) -> tuple[float, float, float, float] | None:
    """``COUNTS_A:KELVIN_A,COUNTS_B:KELVIN_B`` -> (counts_a, kelvin_a, counts_b, kelvin_b)."""
    if text is None:
        return None
    try:
        (ca, ka), (cb, kb) = [tuple(float(x) for x in part.split(":")) for part in text.split(",")]
    except ValueError:
        raise ValueError(f"--two-point {text!r}: expected COUNTS_A:KELVIN_A,COUNTS_B:KELVIN_B") from None
    return ca, ka, cb, kb


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    backend: str = typer.Option(_D.mapper.backend, "--backend", help="rasterizer: auto | cpu | torch | gsplat"),
    iterations: Optional[int] = typer.Option(None, "--iterations", help="optimisation iterations per new keyframe (at 1/--coarse resolution)",
                                             show_default=str(_D.mapper.iters_per_keyframe)),
    init_iterations: Optional[int] = typer.Option(None, "--init-iterations", help="iterations on the first keyframe",
                                                  show_default=str(_D.mapper.init_iterations)),
    final_iterations: Optional[int] = typer.Option(None, "--final-iterations", help="refinement iterations over all keyframes",
                                                   show_default=str(_D.mapper.final_iterations)),
    coarse: Optional[int] = typer.Option(None, "--coarse", help="keyframe iterations render at 1/N resolution (1 = full size)",
                                         show_default=str(_D.mapper.coarse_factor)),
    strategy: str = typer.Option(_D.mapper.densification, "--strategy", help="densification: tomgs (AbsGS + MonoGS) | "
                                 "gsplat-default | gsplat-mcmc (gsplat's own strategies; needs gsplat, mcmc also CUDA)"),
    max_gaussians: Optional[int] = typer.Option(None, "--max-gaussians", help="cap on the number of Gaussians",
                                                show_default=str(_D.mapper.strategy.max_gaussians)),
    no_prior: bool = typer.Option(False, "--no-prior", help="ignore WS/priors (proxy depth = tracked depth, high-error pixels masked)"),
    no_covis: bool = typer.Option(False, "--no-covis-filter", help="keep every tracker keyframe"),
    no_appearance: bool = typer.Option(False, "--no-appearance",
                                       help="no per-keyframe appearance fields (the map alone fits every frame's tone)"),
    support_gap: Optional[int] = typer.Option(None, "--support-gap",
                                              help="add tracked non-keyframes as photometric-only views so that mapping "
                                                   "views are at most N frames apart (0 = tracker keyframes only)",
                                              show_default=str(_D.support_gap)),
    target: str = typer.Option(_D.target, "--target", help="what the map fits: enhanced (8-bit frames) | "
                               "radiometric (NUC-corrected counts; 14/16-bit input) | auto (radiometric for 14/16-bit)"),
    appearance_model: str = typer.Option(_D.mapper.appearance.model, "--appearance", help="per-frame terms of an enhanced map: grid "
                                         "(16-px gain/bias fields per frame: best 8-bit renders, but the map alone "
                                         "matches no frame) | global (one gain and offset per frame); radiometric "
                                         "maps always use global"),
    sensor_field: Optional[int] = typer.Option(None, "--sensor-field", help="radiometric: cells (px) of the "
                                               "camera-fixed gain/offset field shared by all frames (0 = none)",
                                               show_default=str(_D.sensor_field_px)),
    kelvin_per_count: Optional[float] = typer.Option(None, "--kelvin-per-count", help="linear temperature "
                                                     "calibration, K per count (e.g. FLIR TLinear 0.01)"),
    kelvin_offset: float = typer.Option(_D.kelvin_offset, "--kelvin-offset", help="kelvin at 0 counts (with --kelvin-per-count)"),
    two_point: Optional[str] = typer.Option(None, "--two-point", help="calibration from two known temperatures: "
                                            "COUNTS_A:KELVIN_A,COUNTS_B:KELVIN_B"),
    submaps: str = typer.Option(_D.submaps.count, "--submaps", help="split the keyframes into N overlapping "
                                "submaps along the trajectory, mapped one by one (each resumable) and merged "
                                "into one PLY; auto = one per "
                                "--submap-keyframes keyframes; 1 = one map"),
    submap_keyframes: int = typer.Option(_D.submaps.max_keyframes, "--submap-keyframes",
                                         help="--submaps auto: one submap per this many keyframes"),
    submap_overlap: int = typer.Option(_D.submaps.overlap, "--submap-overlap",
                                       help="neighbouring keyframes each submap also maps on each side"),
    submap_covis: float = typer.Option(_D.submaps.covis_min, "--submap-covis",
                                       help="a keyframe elsewhere (a revisit) joins a submap when this fraction "
                                            "of its depth lies in view of the submap's own keyframes"),
    ray: bool = typer.Option(_D.ray, "--ray", help="map the submaps as parallel Ray tasks (local Ray, or the "
                             "cluster at RAY_ADDRESS / --ray-address; pip install -e \".[cluster]\")"),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="with --ray: the Ray cluster to join"),
    seed: int = typer.Option(_D.mapper.seed, "--seed", help="random seed"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date (discards a checkpoint)"),
) -> None:
    """Proxy depth + Gaussian map with the tracked poses fixed -> WS/proxy_depth, WS/map/splats.ply."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.map import run

    mc = MapConfig(backend=backend, seed=seed, covis_filter=not no_covis, densification=strategy)
    if iterations is not None:
        mc.iters_per_keyframe = iterations
    if init_iterations is not None:
        mc.init_iterations = init_iterations
    if final_iterations is not None:
        mc.final_iterations = final_iterations
    if coarse is not None:
        mc.coarse_factor = coarse
    mc.appearance.enabled = not no_appearance
    mc.appearance.model = appearance_model
    if max_gaussians is not None:
        mc.strategy.max_gaussians = max_gaussians
    cfg = MapStageConfig(use_prior=not no_prior, mapper=mc, target=target, kelvin_per_count=kelvin_per_count,
                         kelvin_offset=kelvin_offset, two_point=_two_point(two_point))
    if sensor_field is not None:
        cfg.sensor_field_px = sensor_field
    if support_gap is not None:
        cfg.support_gap = support_gap
    cfg.submaps.count = submaps
    cfg.submaps.max_keyframes = submap_keyframes
    cfg.submaps.overlap = submap_overlap
    cfg.submaps.covis_min = submap_covis
    cfg.ray, cfg.ray_address = ray, ray_address
    print_result(run(Workspace(ws), cfg, force=force))
