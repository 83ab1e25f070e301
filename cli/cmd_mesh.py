"""`tomgs mesh` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.mesh import CleanupConfig, MeshConfig, TSDFConfig


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    voxel: Optional[float] = typer.Option(None, "--voxel", help="TSDF voxel size (default: scene extent / 192)"),
    target_faces: int = typer.Option(CleanupConfig.target_faces, "--target-faces", help="quadric decimation target (0 = off)"),
    min_alpha: float = typer.Option(MeshConfig.min_alpha, "--min-alpha", help="use rendered depth where the map is at least this opaque"),
    poisson: bool = typer.Option(False, "--poisson", help="also screened Poisson from Gaussian centres"),
    backend: str = typer.Option(MeshConfig.backend, "--backend", help="rasterizer: auto | cpu | torch | gsplat"),
    colormap: str = typer.Option(MeshConfig.colormap, "--colormap", help="radiometric maps: vertex colour of the "
                                 "map's value: gray | inferno | ironbow | magma | plasma | viridis | turbo"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """TSDF mesh from rendered depth (+ pymeshlab cleanup) -> WS/mesh/mesh.ply (radiometric maps:
    per-vertex counts and kelvin)."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.mesh import run

    cfg = MeshConfig(tsdf=TSDFConfig(voxel=voxel), cleanup=CleanupConfig(target_faces=target_faces),
                     min_alpha=min_alpha, poisson=poisson, backend=backend, colormap=colormap)
    res = run(Workspace(ws), cfg, force=force)
    print_result(res)
