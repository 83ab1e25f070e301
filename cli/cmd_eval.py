"""`tomgs eval` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.eval import EvalConfig as _D


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth trajectory (default WS/groundtruth.txt)"),
    gt_format: str = typer.Option(_D.gt_format, "--gt-format", help="tum | kitti | euroc | auto"),
    align: str = typer.Option(_D.align, help="trajectory alignment: sim3 | se3 | none"),
    no_lpips: bool = typer.Option(False, "--no-lpips", help="skip LPIPS even if its weights are present"),
    gt_temperature: Optional[Path] = typer.Option(None, "--gt-temperature", help="folder of ground-truth "
                                                  "temperature images (kelvin .npy named like the input frames)"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """ATE (Sim(3)-aligned, as evo ape -as), PSNR, SSIM and LPIPS -> WS/eval/."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.eval import run

    cfg = _D(gt=str(gt) if gt else None, gt_format=gt_format, align=align, lpips=not no_lpips,
                     gt_temperature=str(gt_temperature) if gt_temperature else None)
    print_result(run(Workspace(ws), cfg, force=force))
