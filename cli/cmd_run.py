"""`tomgs run` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli import options
from tomgs_cli.cmd_map import _two_point
from tomgs_cli.common import cli_errors, console
from tomgs_recon.stages.enhance import EnhanceConfig
from tomgs_recon.stages.map import MapStageConfig
from tomgs_recon.stages.pipeline import PipelineConfig
from tomgs_recon.stages.render import RenderConfig
from tomgs_recon.stages.track import TrackConfig


@cli_errors
def command(
    input: Path = typer.Argument(..., help="raw input: image/sequence folder, bag, video file or multi-page "
                                           "TIFF (as for `tomgs ingest`)"),
    ws: Path = typer.Argument(..., help="workspace folder"),
    calib: Optional[Path] = options.CALIB,
    topic: Optional[str] = options.TOPIC,
    resize: str = options.RESIZE,
    fps: Optional[float] = options.FPS,
    frames: Optional[str] = options.FRAMES,
    stride: int = options.STRIDE,
    fov_deg: float = options.FOV_DEG,
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth trajectory for ATE"),
    enhance_method: str = typer.Option(EnhanceConfig.method, "--enhance", help="16->8 bit method"),
    depth_model: str = typer.Option(PipelineConfig.depth_model, "--depth", help="auto | none | external | depth-anything-v2 | zoedepth | metric3d"),
    depth_weights: Optional[Path] = typer.Option(None, "--depth-weights", help="local weights for --depth"),
    operator: str = typer.Option(TrackConfig().tracker.operator, "--operator", help="tracker update operator: flow | droid"),
    track_method: str = typer.Option(TrackConfig.method, "--track-method", help="posing: auto | flow | sfm (see tomgs track --method)"),
    droid_weights: Optional[Path] = typer.Option(None, "--droid-weights", help="droid.pth for --operator droid"),
    backend: str = typer.Option(RenderConfig.backend, "--backend", help="rasterizer: auto | cpu | torch | gsplat"),
    iterations: Optional[int] = typer.Option(None, "--iterations", help="mapping iterations per keyframe"),
    target: str = typer.Option(MapStageConfig.target, "--target", help="what the map fits: enhanced (8-bit frames) | "
                               "radiometric (NUC-corrected counts; 14/16-bit input) | auto (radiometric for 14/16-bit)"),
    appearance_model: str = typer.Option(MapStageConfig().mapper.appearance.model, "--appearance",
                                         help="per-frame terms of an enhanced map: grid | global (see tomgs map --appearance)"),
    kelvin_per_count: Optional[float] = typer.Option(None, "--kelvin-per-count", help="linear temperature "
                                                     "calibration, K per count (e.g. FLIR TLinear 0.01)"),
    kelvin_offset: float = typer.Option(MapStageConfig.kelvin_offset, "--kelvin-offset",
                                        help="kelvin at 0 counts (with --kelvin-per-count)"),
    two_point: Optional[str] = typer.Option(None, "--two-point", help="calibration from two known temperatures: "
                                            "COUNTS_A:KELVIN_A,COUNTS_B:KELVIN_B"),
    submaps: str = typer.Option(MapStageConfig().submaps.count, "--submaps", help="map in N overlapping submaps "
                                "merged into one PLY (auto: by keyframe count; 1 = one map; see tomgs map --submaps)"),
    mesh: bool = typer.Option(False, "--mesh", help="also extract a TSDF mesh"),
    force: bool = typer.Option(False, "--force", help="redo every stage"),
) -> None:
    """Raw thermal -> enhanced -> priors -> poses -> Gaussian map -> renders -> metrics (-> mesh)."""
    from rich.table import Table

    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.pipeline import headline, run_pipeline, summary_rows

    ov: dict[str, dict] = {
        "ingest": {"calib": str(calib) if calib else None, "topic": topic, "resize": resize, "fps": fps,
                   "frames": frames, "stride": stride, "fov_deg": fov_deg, "gt": str(gt) if gt else None},
        "enhance": {"method": enhance_method},
        "track": {"tracker.operator": operator, "method": track_method},
        "map": {"mapper.backend": backend, "target": target, "mapper.appearance.model": appearance_model,
                "kelvin_per_count": kelvin_per_count, "kelvin_offset": kelvin_offset,
                "two_point": _two_point(two_point), "submaps.count": submaps},
        "render": {"backend": backend},
    }
    if depth_weights:
        ov["depth"] = {"weights": str(depth_weights)}
    if droid_weights:
        ov["track"]["tracker.weights"] = str(droid_weights)
    if iterations is not None:
        ov["map"]["mapper.iters_per_keyframe"] = iterations
    if gt:
        ov["eval"] = {"gt": str(gt)}
    cfg = PipelineConfig(input=str(input), mesh=mesh, depth_model=depth_model, overrides=ov, force=force)
    results = run_pipeline(Workspace(ws), cfg)
    table = Table(title=f"tomgs run: {ws}")
    for col in ("stage", "time", "key figures"):
        table.add_column(col)
    for row in summary_rows(results):
        table.add_row(*row)
    console.print(table)
    total = sum(r.seconds for r in results if not r.skipped)
    console.print(f"total {total:.1f} s; workspace {ws}")
    for line in headline(results):
        console.print(line, highlight=False)
