"""Shared CLI plumbing: one-line errors with non-zero exit, warnings, and the stage summary line.

No traceback reaches the user: expected failures (bad input, missing artifacts) print
``error: <what>`` and exit 1; anything else prints ``error: <type>: <message>`` with a hint and
exits 1 too. ``tomgs --debug ...`` (or ``TOMGS_DEBUG=1``) re-raises instead, for the traceback.
Warnings that cores and stage runners log on the ``tomgs`` logger print as ``warning: <what>``.
"""
from __future__ import annotations

import functools
import logging
import os
from typing import Callable

import typer
from rich.console import Console

from tomgs_recon.errors import TomgsError

console = Console(stderr=True)
_EXPECTED = (TomgsError, ValueError, FileNotFoundError, KeyError, OSError)


_debug = False


def debug_enabled() -> bool:
    return _debug or os.environ.get("TOMGS_DEBUG", "").strip() not in ("", "0")


def set_debug(on: bool) -> None:
    """Set by ``tomgs --debug`` for this invocation."""
    global _debug
    _debug = bool(on)


class _WarningHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        console.print(f"[yellow]warning:[/yellow] {record.getMessage()}", highlight=False, soft_wrap=True)


def install_warning_handler() -> None:
    """Print the ``tomgs`` logger's warnings on stderr (once per process)."""
    log = logging.getLogger("tomgs")
    if not any(isinstance(h, _WarningHandler) for h in log.handlers):
        log.addHandler(_WarningHandler(logging.WARNING))
        log.setLevel(logging.INFO)
        log.propagate = False


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def cli_errors(fn: Callable) -> Callable:
    """Turn every failure into one ``error:`` line and exit 1 (``--debug`` shows the traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from tomgs_cli.progress import install as install_progress

        install_warning_handler()
        install_progress()
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except KeyboardInterrupt:
            console.print("[red]error:[/red] interrupted (finished stages are kept; rerun to resume)",
                          highlight=False)
            raise typer.Exit(130)
        except _EXPECTED as e:
            if debug_enabled():
                raise
            console.print(f"[red]error:[/red] {_one_line(e)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1)
        except Exception as e:  # an unexpected failure: still one line, the traceback on request
            if debug_enabled():
                raise
            console.print(f"[red]error:[/red] {type(e).__name__}: {_one_line(e)} "
                          "(rerun with `tomgs --debug ...` for the traceback)", highlight=False, soft_wrap=True)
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
