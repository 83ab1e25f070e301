"""`tomgs depth` command."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.depth import DepthConfig as _D

_MODEL_HELP = (
    "none | external | depth-anything-v2[-small|-base|-large] | zoedepth[-nyu|-kitti|-nyu-kitti] | "
    "metric3d[-vit-small|-vit-large|-vit-giant2|-convnext-large]"
)


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder (after `tomgs enhance`)"),
    model: str = typer.Option(_D.model, "--model", "-m", help=_MODEL_HELP),
    weights: Optional[Path] = typer.Option(
        None, "--weights",
        help="local weights: a Hugging Face model folder (config.json, preprocessor_config.json, "
             "model.safetensors) or a Metric3D checkpoint .pth; default: the Hugging Face cache. "
             "Never downloaded."),
    code: Optional[Path] = typer.Option(None, "--code",
                                        help="metric3d: local clone of YvanYin/Metric3D (holds hubconf.py)"),
    from_dir: Optional[Path] = typer.Option(None, "--from", help="external: folder of maps (.npy, .png, .pfm, .exr)"),
    prior_kind: Optional[str] = typer.Option(None, "--prior-kind",
                                             help="external: depth | disparity (or DIR/meta.json 'kind')"),
    scale: Optional[float] = typer.Option(None, "--scale", help="external 16-bit PNG maps: value = stored / scale"),
    metric: Optional[bool] = typer.Option(None, "--metric/--relative",
                                          help="external: values are metres / relative (default: DIR/meta.json, else relative)"),
    device: str = typer.Option(_D.device, "--device", help="cpu | cuda"),
    batch: int = typer.Option(_D.batch, "--batch", help="frames per network call"),
    input_size: Optional[int] = typer.Option(
        None, "--input-size",
        help="transformers models: network input target SIZE x SIZE (the processor keeps the aspect ratio "
             "and rounds to its multiple); default: the model's own (DA-V2 518). Smaller is faster on CPU"),
    no_preview: bool = typer.Option(False, "--no-preview", help="skip the colour-mapped NNNNNN.png previews"),
    resize_priors: bool = typer.Option(False, "--resize-priors",
                                       help="external: stretch maps whose aspect ratio differs from the frames'"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """Monocular depth priors -> WS/priors/NNNNNN.npy (float32, working resolution) + meta.json."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.depth import DepthConfig, run

    cfg = DepthConfig(model=model, weights=str(weights) if weights else None, code_dir=str(code) if code else None,
                      from_dir=str(from_dir) if from_dir else None, prior_kind=prior_kind, scale=scale,
                      metric=metric, device=device, batch=batch, input_size=input_size, preview=not no_preview,
                      resize_priors=resize_priors)
    print_result(run(Workspace(ws), cfg, force=force))
