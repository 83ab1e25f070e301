"""The one progress style of every ``tomgs`` command: ``label  ███  done/total  info  elapsed  eta``.

Stage runners open bars through :func:`tomgs_recon.stages.progress.progress_bar`; this module is
the renderer the CLI installs for them. Bars opened while another is running (a stage inside
``tomgs run``) are rows of the same live display, so warnings print above them, never through them.
"""
from __future__ import annotations

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tomgs_cli.common import console
from tomgs_recon.stages.progress import set_renderer

_live: Progress | None = None
_open = 0


def _bar(label: str):
    global _live, _open
    if _live is None:
        _live = Progress(TextColumn("[bold]{task.fields[label]}[/bold]"), BarColumn(),
                         MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                         TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False,
                         disable=not console.is_terminal)
        _live.start()
    prog = _live
    task = prog.add_task(label, total=None, label=label, info="")
    _open += 1

    def update(done: int, total: int, info: str = "") -> None:
        prog.update(task, completed=done, total=total, info=info)

    def close() -> None:
        global _live, _open
        _open -= 1
        if _open == 0 and _live is not None:
            _live.stop()
            _live = None

    return update, close


def install() -> None:
    """Draw the stage runners' progress bars on the CLI console."""
    set_renderer(_bar)
