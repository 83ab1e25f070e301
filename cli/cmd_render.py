"""`tomgs render` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.render import RenderConfig as _D


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    poses: Optional[Path] = typer.Option(None, "--poses", help="TUM file or COLMAP model folder to render instead of the held-out frames"),
    out: Optional[Path] = typer.Option(None, "--out", help="output folder for --poses renders"),
    every: int = typer.Option(_D.every, "--every", help="held-out protocol: every N-th frame not used for mapping"),
    video: bool = typer.Option(False, "--video", help="also write an MP4 flythrough along the trajectory"),
    backend: str = typer.Option(_D.backend, "--backend", help="rasterizer: auto | cpu | torch | gsplat"),
    appearance: bool = typer.Option(_D.appearance, "--appearance/--no-appearance",
                                    help="held-out renders with the keyframe appearance interpolated in time "
                                         "(canonical renders go to WS/renders/canonical/)"),
    colormap: str = typer.Option(_D.colormap, "--colormap", help="radiometric previews: gray | inferno | ironbow | "
                                 "magma | plasma | viridis | turbo"),
    term_fit: int = typer.Option(_D.term_fit, "--term-fit", help="radiometric maps: a held-out frame's gain/offset from "
                                 "a line in time through this many nearest mapping frames (0: linear between two)"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
    overwrite: bool = typer.Option(False, "--overwrite", help="--out: replace a folder tomgs did not write "
                                   "(a workspace is never replaced)"),
) -> None:
    """Render gray + depth from the map -> WS/renders/ (held-out frames) or --out."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.render import run

    cfg = _D(every=every, poses=str(poses) if poses else None, out=str(out) if out else None,
                       video=video, backend=backend, appearance=appearance, overwrite=overwrite,
                       colormap=colormap, term_fit=term_fit)
    print_result(run(Workspace(ws), cfg, force=force))
