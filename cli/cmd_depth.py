"""`tomgs depth` command."""
from __future__ import annotations

import typer

from tomgs_cli.common import cli_errors, not_implemented


@cli_errors
def command(ws: str = typer.Argument(..., help="workspace folder")) -> None:
    """(not implemented yet)"""
    not_implemented("depth", "pending")
