"""Progress and warnings of the stage runners, as callbacks: runners never draw or print.

Cores take ``progress: Callable[[int, int, str], None] | None`` and call it with (units done,
units planned, a short status such as the Gaussian count); they never import rich. A stage runner
opens :func:`progress_bar` and hands the callback to the core; warnings go to :func:`warn` (the
``tomgs`` logger). What the user sees is decided by the front end: the CLI installs one renderer
with :func:`set_renderer` (``tomgs_cli.progress``) and a logging handler for the warnings; without
one (library use, tests) the bars are silent.
"""
from __future__ import annotations

import contextlib
import logging
from typing import Callable, Iterator

ProgressFn = Callable[[int, int, str], None]
Renderer = Callable[[str], "tuple[ProgressFn, Callable[[], None]]"]
"""``renderer(label) -> (update(done, total, info), close())``: opens one bar."""

_renderer: Renderer | None = None
_log = logging.getLogger("tomgs")


def set_renderer(renderer: Renderer | None) -> Renderer | None:
    """Install the function that opens a progress bar (None: no bars); returns the previous one."""
    global _renderer
    prev, _renderer = _renderer, renderer
    return prev


def _quiet(done: int, total: int, info: str = "") -> None:
    return None


@contextlib.contextmanager
def progress_bar(label: str, enabled: bool = True) -> Iterator[ProgressFn]:
    """Yield a progress callback ``update(done, total, info="")`` for one bar named ``label``,
    drawn by the installed renderer (a no-op when none is installed or ``enabled`` is false)."""
    if not enabled or _renderer is None:
        yield _quiet
        return
    update, close = _renderer(label)
    try:
        yield update
    finally:
        close()


def warn(message: str) -> None:
    """Report a warning to the user (the CLI prints ``warning: <message>``)."""
    _log.warning(message)
