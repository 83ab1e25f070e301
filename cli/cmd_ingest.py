"""`tomgs ingest` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli import options
from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.ingest import IngestConfig as _D


@cli_errors
def command(
    input: Path = typer.Argument(..., help="image folder / sequence folder (thermal/, Thermal/data/), bag "
                                           "(ROS1 .bag, ROS2 folder, .db3, .mcap), video file (.avi, .mp4, "
                                           ".mkv, ...) or multi-page TIFF"),
    ws: Path = typer.Argument(..., help="workspace folder to create"),
    calib: Optional[Path] = options.CALIB,
    topic: Optional[str] = options.TOPIC,
    resize: str = options.RESIZE,
    mask: Optional[Path] = typer.Option(None, "--mask", help="static mask of the input size (0 = ignore)"),
    fps: Optional[float] = options.FPS,
    frames: Optional[str] = options.FRAMES,
    stride: int = options.STRIDE,
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground truth (TUM, KITTI, EuRoC CSV); "
                                                         "default: INPUT/groundtruth.txt"),
    gt_format: str = typer.Option(_D.gt_format, "--gt-format", help="auto | tum | kitti | euroc"),
    fov_deg: float = options.FOV_DEG,
    no_self_calib: bool = typer.Option(False, "--no-self-calib", help="no calibration file: use the "
                                       "--fov-deg guess as it is (no self-calibration)"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """Read raw frames, undistort, resize -> WS/raw, frames.json, camera.json (+ mask.png, groundtruth.txt)."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.ingest import IngestConfig, run

    cfg = IngestConfig(input=str(input), calib=str(calib) if calib else None, topic=topic, resize=resize,
                       mask=str(mask) if mask else None, fps=fps, frames=frames, stride=stride,
                       gt=str(gt) if gt else None,
                       gt_format=gt_format, fov_deg=fov_deg, self_calibrate=not no_self_calib)
    print_result(run(Workspace(ws), cfg, force=force))
