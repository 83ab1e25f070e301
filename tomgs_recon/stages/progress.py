"""The progress display of the stage runners: cores report through a plain callback, this draws it.

Cores take ``progress: Callable[[int, int, str], None] | None`` and call it with (units done,
units planned, a short status such as the Gaussian count); they never import rich. A stage runner
opens :func:`progress_bar` and hands the callback to the core.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

ProgressFn = Callable[[int, int, str], None]
_console = Console(stderr=True)


@contextlib.contextmanager
def progress_bar(label: str, enabled: bool = True) -> Iterator[ProgressFn | None]:
    """Yield a progress callback drawing one bar ``label  ███  done/total  status  elapsed  eta``
    on stderr (None when ``enabled`` is false: the core then reports nothing)."""
    if not enabled:
        yield None
        return
    with Progress(TextColumn(f"[bold]{label}[/bold]"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=_console, transient=False) as prog:
        task = prog.add_task(label, total=None, info="")

        def update(done: int, total: int, info: str = "") -> None:
            prog.update(task, completed=done, total=total, info=info)
        yield update
