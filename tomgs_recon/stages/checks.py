"""Option checks shared by the stage configs' ``check()`` (as COLMAP's ``Options::Check``): each
raises :class:`InputError` with one line naming the option (as its command-line flag) and value."""
from __future__ import annotations

import math
from typing import Iterable

from tomgs_recon.errors import InputError


def flag(name: str) -> str:
    """The command-line spelling of config field ``name`` (``support_gap`` -> ``--support-gap``)."""
    return name if name.startswith("--") else "--" + name.replace("_", "-")


def one_of(name: str, value, choices: Iterable, allow_none: bool = False) -> None:
    choices = tuple(choices)
    if (value is None and allow_none) or value in choices:
        return
    raise InputError(f"{flag(name)} {value!r}: unknown (choose from {', '.join(map(str, choices))})")


def at_least(name: str, value, lo, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= lo):
        raise InputError(f"{flag(name)} {value}: must be >= {lo}")


def positive(name: str, value, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise InputError(f"{flag(name)} {value}: must be a finite value > 0")


def within(name: str, value, lo, hi, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        raise InputError(f"{flag(name)} {value}: must be in [{lo}, {hi}]")
