"""Shared CLI plumbing: one-line errors with non-zero exit, and the stage summary line."""
from __future__ import annotations

import functools
from typing import Callable

import typer
from rich.console import Console

from tomgs_recon.errors import TomgsError

console = Console(stderr=True)


def cli_errors(fn: Callable) -> Callable:
    """Turn expected failures into ``error: <one line>`` and exit 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (TomgsError, ValueError, FileNotFoundError, KeyError, OSError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            console.print(f"[red]error:[/red] {msg}", highlight=False, soft_wrap=True)
            raise typer.Exit(1)

    return wrapper


def print_result(result) -> None:
    """Print a stage's timing and key figures (``StageResult``)."""
    if result.skipped:
        console.print(f"[dim]{result.name}: up to date, skipped (use --force to redo)[/dim]")
        return
    figs = ", ".join(f"{k}={_fmt(v)}" for k, v in result.figures.items() if not isinstance(v, (dict, list)))
    console.print(f"[green]{result.name}[/green] done in {result.seconds:.1f} s  {figs}", highlight=False)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


