"""`tomgs track` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.track import TrackConfig

_D = TrackConfig()


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    operator: str = typer.Option(_D.tracker.operator, "--operator", help="update operator: flow (checkpoint-free) | droid"),
    weights: Optional[Path] = typer.Option(None, "--weights", help="droid.pth for --operator droid"),
    device: str = typer.Option(_D.tracker.device, "--device", help="cpu | cuda (droid operator)"),
    no_prior: bool = typer.Option(False, "--no-prior", help="ignore WS/priors (no DSO layer)"),
    tracking_image: str = typer.Option(_D.tracking_image, "--tracking-image",
                                       help="what the tracker sees: local (normalised raw frames) "
                                            "| enhanced (the 8-bit enhanced frames)"),
    filter_thresh: Optional[float] = typer.Option(None, "--filter-thresh",
                                                  help="motion filter threshold, grid px at DROID size",
                                                  show_default=str(_D.tracker.frontend.filter_thresh)),
    keyframe_thresh: Optional[float] = typer.Option(None, "--keyframe-thresh",
                                                    help="redundant-keyframe threshold",
                                                    show_default=str(_D.tracker.frontend.keyframe_thresh)),
    no_backend: bool = typer.Option(False, "--no-backend", help="skip the final global BA"),
    no_loop_closure: bool = typer.Option(False, "--no-loop-closure", help="no loop closure on revisits "
                                         "(retrieval, verification, pose graph before the global BA)"),
    text: bool = typer.Option(False, "--text", help="write the COLMAP model as text"),
    method: str = typer.Option(_D.method, "--method", help="auto (sfm for photo sets, flow for video, sfm when "
                               "flow loses many frames) | flow | sfm (pycolmap SfM on the enhanced frames)"),
    from_colmap: Optional[Path] = typer.Option(None, "--from-colmap", help="import poses from a COLMAP model "
                                               "folder (images matched by name) instead of tracking"),
    from_tum: Optional[Path] = typer.Option(None, "--from-tum", help="import poses from a TUM file "
                                            "(matched by timestamp) instead of tracking"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """TIO odometry: factor graph + dense BA + DSO -> WS/tracking (trajectory.txt, sparse/0, depth/)."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.track import run

    cfg = TrackConfig(text=text, tracking_image=tracking_image, method=method,
                      from_colmap=str(from_colmap) if from_colmap else None,
                      from_tum=str(from_tum) if from_tum else None)
    cfg.tracker.operator, cfg.tracker.weights = operator, str(weights) if weights else None
    cfg.tracker.device, cfg.tracker.use_prior = device, not no_prior
    if filter_thresh is not None:
        cfg.tracker.frontend.filter_thresh = filter_thresh
    if keyframe_thresh is not None:
        cfg.tracker.frontend.keyframe_thresh = keyframe_thresh
    if no_backend:
        cfg.tracker.backend.enabled = False
    if no_loop_closure:
        cfg.tracker.loop.enabled = False
    print_result(run(Workspace(ws), cfg, force=force))
