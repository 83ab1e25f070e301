"""`tomgs calibrate` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.calibrate import CalibrateConfig as _D


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="ingested workspace folder"),
    model: str = typer.Option(_D.model, "--model", help="RADIAL (focal, k1, k2) | SIMPLE_RADIAL (focal, k1)"),
    max_frames: int = typer.Option(_D.max_frames, "--max-frames", help="evenly strided subset of at most N frames"),
    fov_deg: Optional[float] = typer.Option(None, "--fov-deg", help="start from this horizontal field of view "
                                            "(default: the current camera.json focal length)"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """Self-calibrate focal length and radial distortion from WS/raw (SfM); updates camera.json and WS/raw."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.calibrate import CalibrateConfig, run

    cfg = CalibrateConfig(model=model.upper(), max_frames=max_frames, fov_deg=fov_deg)
    print_result(run(Workspace(ws), cfg, force=force))
