"""`tomgs batch` command."""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer

from tomgs_cli.common import cli_errors, console
from tomgs_formats.batchlist import normalise_options, parse_option
from tomgs_recon.stages.batch import BatchConfig

_D = BatchConfig()


def _short(path: str) -> str:
    """``path`` relative to the current folder when it lies below it (the table stays narrow)."""
    rel = os.path.relpath(path)
    return path if rel.startswith("..") else rel


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


@cli_errors
def command(
    list_file: Path = typer.Argument(..., metavar="LIST", help="recordings: a text file of `INPUT WORKSPACE "
                                     "[STAGE.FIELD=VALUE ...]` lines or a YAML list of {input, workspace, "
                                     "options}; relative paths are taken from LIST's folder"),
    workers: Optional[int] = typer.Option(None, "--workers", help="recordings at once (default: locally one per "
                                          "--cpus-per-task cores; on a cluster as many as it schedules)"),
    cpus_per_task: int = typer.Option(_D.cpus_per_task, "--cpus-per-task", help="CPUs each recording reserves on Ray"),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to run on (default: "
                                              "$RAY_ADDRESS, else a local Ray)"),
    ray: str = typer.Option(_D.ray, "--ray", help="auto: Ray when installed, else one by one | on | off"),
    retries: int = typer.Option(_D.retries, "--retries", help="Ray reruns of a recording whose worker died"),
    option: Optional[List[str]] = typer.Option(None, "--option", "-o", help="STAGE.FIELD=VALUE (or mesh=true, "
                                               "depth_model=none) for every recording; repeatable; a list "
                                               "entry's own options win"),
    summary: Optional[Path] = typer.Option(None, "--summary", help="summary JSON (default: beside LIST, its name "
                                           "without the suffix + .summary.json)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a --summary file tomgs did not write"),
    force: bool = typer.Option(False, "--force", help="redo every stage of every recording"),
) -> None:
    """Run the whole pipeline over every recording of LIST (Ray tasks), resuming finished stages."""
    from rich.table import Table

    from tomgs_recon.stages.batch import run

    opts = normalise_options(dict(parse_option(o, "--option") for o in option or []), "--option")
    cfg = BatchConfig(ray=ray, ray_address=ray_address, workers=workers, cpus_per_task=cpus_per_task,
                      retries=retries, summary=str(summary) if summary else None, overwrite=overwrite,
                      force=force, options=opts)

    def started(engine: str, n: int) -> None:
        console.print(f"tomgs batch: {n} recording(s); {engine}", highlight=False)

    def done(row: dict) -> None:
        note = f": {row['error']}" if row["error"] else ""
        console.print(f"  {_short(row['workspace'])}: {row['status']} in {row['seconds']:.1f} s{note}", highlight=False,
                      soft_wrap=True)

    report = run(list_file, cfg, on_done=done, on_start=started)
    table = Table(title=f"tomgs batch: {list_file}")
    for col in ("recording", "frames", "ATE m", "ATE %path", "PSNR dB", "time s", "status"):
        table.add_column(col)
    for r in report.rows:
        table.add_row(_short(r["workspace"]), _fmt(r["frames"], "d"), _fmt(r["ate_rmse"], ".4f"),
                      _fmt(r["ate_percent_path"], ".2f"), _fmt(r["psnr"], ".2f"), _fmt(r["seconds"], ".1f"),
                      r["status"] if r["status"] != "failed" else "[red]failed[/red]")
    console.print(table)
    for r in report.rows:
        if r["status"] == "failed":
            console.print(f"[red]error:[/red] {r['source']}: {_short(r['workspace'])}: {r['error']}", highlight=False,
                          soft_wrap=True)
    console.print(f"summary: {report.summary_path}", highlight=False)
    if report.failed:
        console.print(f"{report.failed} of {len(report.rows)} recording(s) failed; rerun the same command to "
                      "resume them", highlight=False)
        raise typer.Exit(1)
