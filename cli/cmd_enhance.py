"""`tomgs enhance` command."""
from __future__ import annotations

from pathlib import Path

import typer

from tomgs_cli.common import cli_errors, console, print_result
from tomgs_recon.stages.enhance import METHODS, EnhanceConfig as _D


@cli_errors
def command(
    ws: Path = typer.Argument(..., help="workspace folder (after `tomgs ingest`)"),
    method: str = typer.Option(_D.method, "--method", help=" | ".join(METHODS)),
    t_les: float = typer.Option(_D.t_les, "--t-les", help="Fieldscale LES threshold T_LES in raw counts "
                                                       "(the paper's value; the reference code uses 400)"),
    fieldscale_reference: bool = typer.Option(
        False, "--fieldscale-reference",
        help="reproduce the published Fieldscale code exactly (LES twice on the max grid, none on the "
             "min grid, in-place integer scan)"),
    per_frame: bool = typer.Option(_D.per_frame, "--per-frame",
                                   help="Fieldscale without the sequence-mode field EMA (0.1 new / 0.9 old)"),
    clahe: bool = typer.Option(_D.clahe, "--clahe/--no-clahe",
                               help="Fieldscale final CLAHE 2.0/8x8 (as in the paper reproduction)"),
    gamma: float = typer.Option(_D.gamma, "--gamma", help="Fieldscale gamma (the reference code's value)"),
    window: int = typer.Option(_D.window, "--window", help="Shin's method: frames per window"),
    three_channel: bool = typer.Option(False, "--three-channel", help="write 3-channel (gray replicated) PNGs"),
    nuc: bool = typer.Option(_D.nuc, "--nuc/--no-nuc",
                             help="scene-based removal of residual fixed-pattern noise (column stripes, pixel offsets)"),
    report: bool = typer.Option(False, "--report",
                                help="also write WS/enhanced/report.json + a contact sheet comparing all methods"),
    force: bool = typer.Option(False, "--force", help="redo even if up to date"),
) -> None:
    """16->8-bit conversion -> WS/enhanced/NNNNNN.png; marks frozen (NUC) frames and gaps in frames.json."""
    from tomgs_formats.reports import read_enhance_report
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.enhance import EnhanceConfig, run

    cfg = EnhanceConfig(method=method, t_les=t_les, reference=fieldscale_reference, per_frame=per_frame,
                        clahe=clahe, gamma=gamma, window=window, three_channel=three_channel, report=report,
                        nuc=nuc)
    result = run(Workspace(ws), cfg, force=force)
    print_result(result)
    if report and not result.skipped:
        rep = read_enhance_report(Workspace(ws))
        for name, f in rep["methods"].items():
            console.print(f"  {name:17s} entropy={f['entropy']:.2f} rms_contrast={f['rms_local_contrast']:.1f} "
                          f"saturated={f['saturated_pct']:.2f}% flicker={f['flicker']:.3f} "
                          f"ms/frame={f['ms_per_frame']:.1f}", highlight=False, soft_wrap=True)
