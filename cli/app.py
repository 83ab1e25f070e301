"""The ``tomgs`` typer application: one sub-command per stage, each defined in ``cmd_<stage>.py``."""
from __future__ import annotations

import importlib
from typing import Optional

import click
import typer
from typer.core import TyperGroup

from tomgs_cli.common import set_debug
from tomgs_recon import __version__

# name -> one-line help; each is defined in cmd_<name>.py, imported only when that command runs or
# shows its own help (a stage module brings its configs and their cores, torch included)
STAGES = {
    "ingest": "Read raw frames (folder or bag), undistort, resize -> WS/raw, frames.json, camera.json.",
    "calibrate": "Self-calibrate focal length and radial distortion from the frames (SfM) -> camera.json.",
    "enhance": "16->8 bit conversion (Fieldscale, Shin, CLAHE, ...) + frozen-frame flags -> WS/enhanced.",
    "depth": "Monocular depth priors (Depth Anything V2, ZoeDepth, Metric3D, imported) -> WS/priors.",
    "track": "TIO odometry: factor graph + dense BA + DSO depth fusion -> WS/tracking (COLMAP, TUM).",
    "map": "Proxy depth and a Gaussian-splatting map from the fixed poses -> WS/map/splats.ply.",
    "render": "Render gray and depth from the map for held-out or given poses -> WS/renders.",
    "eval": "ATE, PSNR, SSIM, LPIPS -> WS/eval/metrics.json, tables and plots.",
    "export": "Export a COLMAP dataset, a standard 3DGS PLY or a trajectory.",
    "mesh": "TSDF mesh from rendered depth (+ pymeshlab cleanup) -> WS/mesh/mesh.ply.",
    "run": "Run every stage from raw input to evaluated map, skipping finished stages.",
    "batch": "Run the whole pipeline over a list of recordings as Ray tasks (resumable), with a summary.",
    "simulate": "Render a synthetic raw thermal sequence with ground truth.",
}


def stage_command(name: str) -> click.Command:
    """The click command of ``tomgs <name>`` (its module imported now)."""
    mod = importlib.import_module(f"tomgs_cli.cmd_{name}")
    sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    sub.command(name, help=STAGES[name])(mod.command)
    cmd = typer.main.get_command(sub)
    cmd.name = name
    return cmd


class _LazyStages(TyperGroup):
    """The sub-commands, loaded on first use; the top-level help lists them from :data:`STAGES`."""

    _listing = False
    _loaded: dict[str, click.Command] = {}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(STAGES)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in STAGES:
            return None
        if self._listing:
            return click.Command(name, help=STAGES[name])
        if name not in self._loaded:
            self._loaded[name] = stage_command(name)
        return self._loaded[name]

    def format_help(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


app = typer.Typer(
    name="tomgs",
    cls=_LazyStages,
    help="Reconstruction for monocular thermal-infrared sequences: ingest -> enhance -> depth -> "
         "track -> map -> render/eval/export/mesh. Every stage reads and writes a workspace folder.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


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
