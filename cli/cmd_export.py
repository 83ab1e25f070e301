"""`tomgs export` command."""
from __future__ import annotations

from pathlib import Path

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.export import ExportConfig as _D


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    kind: str = typer.Argument(..., help="colmap | ply | traj"),
    out: Path = typer.Argument(..., help="output folder (colmap) or file (ply, traj)"),
    layout: str = typer.Option(_D.layout, "--layout", help="ply: dc (SH degree 0: viewers; graphdeco with sh_degree 0) "
                               "| full (62-float graphdeco layout, zero higher SH bands and normals)"),
    colormap: str = typer.Option(_D.colormap, "--colormap", help="ply: colour of the map's value: gray | inferno | "
                                 "ironbow | magma | plasma | viridis | turbo"),
    fmt: str = typer.Option(_D.traj_format, "--format", help="traj: tum | kitti"),
    include_frozen: bool = typer.Option(False, "--include-frozen", help="colmap: also export frozen (FFC) frames"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an OUT that tomgs did not write "
                                   "(a non-empty folder, an existing file); a workspace is never replaced"),
) -> None:
    """Export a COLMAP dataset (images/ + sparse/0), a standard 3DGS PLY, or the trajectory."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.export import run

    cfg = _D(kind=kind, out=str(out), layout=layout, colormap=colormap, traj_format=fmt, include_frozen=include_frozen,
                       overwrite=overwrite)
    print_result(run(Workspace(ws), cfg))
