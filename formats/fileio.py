"""Reading one JSON document or one ``.npy`` array, with the error every reader gives: one
``InputError`` line naming the file and what it should have been."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from tomgs_recon.errors import InputError, MissingArtifactError


def read_json(path: str | Path, what: str):
    """The JSON value in ``path``; an unreadable or undecodable file is ``InputError("{path}: {what} (...)")``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: {what} ({e})") from e


def read_npy(path: str | Path, what: str) -> np.ndarray:
    """The array in ``path`` (never a pickle); unreadable is ``InputError("{path}: {what} (...)")``."""
    path = Path(path)
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: {what} ({e})") from e


def read_doc(path: str | Path, what: str, parse: Callable, missing: str | None = None):
    """``parse(value)`` of the JSON document at ``path``, the shared shape of every document reader.

    Absent: ``None``, or ``MissingArtifactError("{path}: missing ({missing})")`` when ``missing`` says
    what makes it. Undecodable, or ``parse`` failing on the wrong structure (KeyError, TypeError,
    ValueError, AttributeError): ``InputError("{path}: malformed {what} (...)")``."""
    path = Path(path)
    if not path.exists():
        if missing is None:
            return None
        raise MissingArtifactError(f"{path}: missing ({missing})")
    d = read_json(path, f"malformed {what}")
    try:
        return parse(d)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: malformed {what} ({e})") from e
