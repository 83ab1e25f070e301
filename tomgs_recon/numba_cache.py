"""Where numba caches compiled kernels: one rule for every ``@njit(cache=True)`` module of tomgs.

numba writes its cache beside the module (``__pycache__``). When that folder is not writable (a
read-only install) and ``NUMBA_CACHE_DIR`` is not set, :func:`configure` points numba at
``$XDG_CACHE_HOME/tomgs/numba`` (default ``~/.cache/tomgs/numba``) or, failing that,
``<tmp>/tomgs-numba-<uid>``. Set ``NUMBA_CACHE_DIR`` to override. Call :func:`configure` before a
module's first ``@njit``.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=d, prefix=".w", delete=True):
            pass
        return True
    except OSError:
        return False


def choose_cache_dir(module_dir: Path | str) -> str | None:
    """Folder numba should cache into, or None when its default (``module_dir/__pycache__``) works."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    if _writable(Path(module_dir) / "__pycache__"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    uid = os.getuid() if hasattr(os, "getuid") else 0
    for cand in (Path(base) / "tomgs" / "numba", Path(tempfile.gettempdir()) / f"tomgs-numba-{uid}"):
        if _writable(cand):
            return str(cand)
    return None


def configure(module_file: str | Path) -> str | None:
    """Apply :func:`choose_cache_dir` for the module at ``module_file``; returns the folder chosen."""
    cache = choose_cache_dir(Path(module_file).parent)
    if cache and not os.environ.get("NUMBA_CACHE_DIR"):
        import numba

        os.environ["NUMBA_CACHE_DIR"] = cache
        numba.config.CACHE_DIR = cache
    return cache
