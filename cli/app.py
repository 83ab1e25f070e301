"""The ``tomgs`` typer application: one sub-command per stage, each defined in ``cmd_<stage>.py``."""
from __future__ import annotations

from typing import Optional

import typer

from tomgs_cli import (cmd_calibrate, cmd_depth, cmd_enhance, cmd_eval, cmd_export, cmd_ingest, cmd_map, cmd_mesh,
                       cmd_render, cmd_run, cmd_simulate, cmd_track)
from tomgs_cli.common import set_debug
from tomgs_recon import __version__

app = typer.Typer(
    name="tomgs",
    help="Reconstruction for monocular thermal-infrared sequences: ingest -> enhance -> depth -> "
         "track -> map -> render/eval/export/mesh. Every stage reads and writes a workspace folder.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_STAGES = [
    ("ingest", cmd_ingest, "Read raw frames (folder or bag), undistort, resize -> WS/raw, frames.json, camera.json."),
    ("calibrate", cmd_calibrate, "Self-calibrate focal length and radial distortion from the frames (SfM) -> camera.json."),
    ("enhance", cmd_enhance, "16->8 bit conversion (Fieldscale, Shin, CLAHE, ...) + frozen-frame flags -> WS/enhanced."),
    ("depth", cmd_depth, "Monocular depth priors (Depth Anything V2, ZoeDepth, Metric3D, imported) -> WS/priors."),
    ("track", cmd_track, "TIO odometry: factor graph + dense BA + DSO depth fusion -> WS/tracking (COLMAP, TUM)."),
    ("map", cmd_map, "Proxy depth and a Gaussian-splatting map from the fixed poses -> WS/map/splats.ply."),
    ("render", cmd_render, "Render gray and depth from the map for held-out or given poses -> WS/renders."),
    ("eval", cmd_eval, "ATE, PSNR, SSIM, LPIPS -> WS/eval/metrics.json, tables and plots."),
    ("export", cmd_export, "Export a COLMAP dataset, a standard 3DGS PLY or a trajectory."),
    ("mesh", cmd_mesh, "TSDF mesh from rendered depth (+ pymeshlab cleanup) -> WS/mesh/mesh.ply."),
    ("run", cmd_run, "Run every stage from raw input to evaluated map, skipping finished stages."),
    ("simulate", cmd_simulate, "Render a synthetic raw thermal sequence with ground truth."),
]
for _name, _mod, _help in _STAGES:
    app.command(_name, help=_help)(_mod.command)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tomgs {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                           help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show the full traceback of a failure (for bug reports)."),
) -> None:
    """tomgs: thermal odometry and Gaussian-splatting reconstruction."""
    set_debug(debug)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
