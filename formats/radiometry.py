"""``WS/map/radiometry.json`` and ``WS/map/nuc_pattern.npy``: what turns the radiometric map's
value back into counts and kelvin, and the fixed pattern its training frames were corrected with.

``radiometry.json``::

    {"target": "radiometric" | "enhanced",
     "lo": counts at value 0, "hi": counts at value 1, "bits": 16,
     "kelvin_per_count": K per count or null, "kelvin_offset": K at 0 counts,
     "note": "..."}

``nuc_pattern.npy``: float32 [H, W] pattern in counts (absent when no correction was applied).
Float images (kelvin renders) are ``.npy`` float32 [H, W]. Written atomically; malformed files
raise ``InputError`` naming them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tomgs_formats.fileio import read_npy
from tomgs_formats.workspace import atomic_file, write_text_atomic
from tomgs_recon.errors import InputError

TARGETS = ("radiometric", "enhanced")


def write_radiometry(path: str | Path, target: str, rad: dict | None) -> None:
    """``rad``: the fields of ``tomgs_recon.mapping.radiometry.Radiometry`` (None for enhanced maps)."""
    if target not in TARGETS:
        raise ValueError(f"radiometry target {target!r}: choose {' or '.join(TARGETS)}")
    doc = {"target": target, **(rad or {}),
           "note": "map value v -> counts lo + v * (hi - lo); kelvin = kelvin_per_count * counts + kelvin_offset"}
    write_text_atomic(Path(path), json.dumps(doc, indent=1))


def read_radiometry(path: str | Path) -> tuple[str, dict | None]:
    """(target, Radiometry fields or None); ("enhanced", None) when the file is absent."""
    path = Path(path)
    if not path.exists():
        return "enhanced", None
    try:
        d = json.loads(path.read_text())
        target = d["target"]
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}")
        if target == "enhanced":
            return target, None
        rad = {"lo": float(d["lo"]), "hi": float(d["hi"]), "bits": int(d.get("bits", 16)),
               "kelvin_per_count": None if d.get("kelvin_per_count") is None else float(d["kelvin_per_count"]),
               "kelvin_offset": float(d.get("kelvin_offset", 0.0))}
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: malformed radiometry file ({e})") from e
    if not (np.isfinite(rad["lo"]) and np.isfinite(rad["hi"]) and rad["hi"] > rad["lo"]):
        raise InputError(f"{path}: lo/hi must be finite with lo < hi")
    return target, rad


def write_float_image(path: str | Path, arr: np.ndarray) -> None:
    a = np.asarray(arr, np.float32)
    if a.ndim != 2:
        raise ValueError(f"{path}: float images are 2-D, got {a.shape}")
    with atomic_file(Path(path)) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, a, allow_pickle=False)


def read_float_image(path: str | Path) -> np.ndarray:
    path = Path(path)
    a = read_npy(path, "not a float image")
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.floating):
        raise InputError(f"{path}: expected a 2-D float array, got {a.dtype} {a.shape}")
    return a.astype(np.float32)
