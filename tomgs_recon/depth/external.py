"""Imported prior maps (``--model external --from DIR``): frame matching and clean-up (pure).

Maps are matched to frames by file stem. A frame accepts, in this order, the workspace stem
(``000042``), the stem of its recorded name (``frames.json`` ``name``) and the stem of its original
source (``frames.json`` ``source``, e.g. ``thermal/frame_0042.tiff`` -> ``frame_0042``). The kind
(depth or disparity) must be declared, by ``--prior-kind`` or by ``DIR/meta.json``; when both are
given they must agree. File reading lives in :mod:`tomgs_formats.priors`.
"""
from __future__ import annotations

from pathlib import PurePath
from typing import Mapping, Sequence, TypeVar

import numpy as np

from tomgs_recon.depth.base import clean_map, resize_map
from tomgs_recon.errors import InputError

P = TypeVar("P")


def candidate_stems(stem: str, name: str = "", source: str = "") -> list[str]:
    """Stems a frame's imported map may carry, most specific first (duplicates removed)."""
    out: list[str] = []
    for s in (stem, PurePath(name).stem if name else "", PurePath(source).stem if source else ""):
        if s and s not in out:
            out.append(s)
    return out


def match_maps(frames: Sequence[tuple[str, str, str]], available: Mapping[str, P], folder: str = "DIR") -> list[P]:
    """One map per frame from ``available`` (``{stem: item}``); ``frames`` are (stem, name, source).

    Raises :class:`InputError` naming the first frame without a map (and how many lack one).
    """
    chosen: list[P] = []
    missing: list[tuple[str, list[str]]] = []
    for stem, name, source in frames:
        cands = candidate_stems(stem, name, source)
        hit = next((available[c] for c in cands if c in available), None)
        if hit is None:
            missing.append((stem, cands))
        else:
            chosen.append(hit)
    if missing:
        stem, cands = missing[0]
        more = f" ({len(missing)} of {len(frames)} frames have no map)" if len(missing) > 1 else ""
        raise InputError(f"{folder}: no prior map for frame {stem} (looked for stems "
                         f"{', '.join(cands)}){more}")
    return chosen


def resolve_kind(flag_kind: str | None, meta_kind: str | None, meta_path: str = "DIR/meta.json") -> str:
    """The declared prior kind: ``--prior-kind`` and/or ``DIR/meta.json``, which must agree."""
    for k, where in ((flag_kind, "--prior-kind"), (meta_kind, meta_path)):
        if k is not None and k not in ("depth", "disparity"):
            raise InputError(f"{where}: prior kind must be 'depth' or 'disparity', got {k!r}")
    if flag_kind and meta_kind and flag_kind != meta_kind:
        raise InputError(f"--prior-kind {flag_kind} contradicts {meta_path} kind {meta_kind!r}")
    kind = flag_kind or meta_kind
    if kind is None:
        raise InputError(f"external priors need --prior-kind depth|disparity (no kind in {meta_path})")
    return kind


def resolve_scale(flag_scale: float | None, meta_scale: float | None, meta_path: str = "DIR/meta.json") -> float | None:
    """The PNG scale: ``--scale`` and/or ``DIR/meta.json`` (must agree when both are given)."""
    if flag_scale is not None and meta_scale is not None and not np.isclose(flag_scale, meta_scale):
        raise InputError(f"--scale {flag_scale} contradicts {meta_path} scale {meta_scale}")
    s = flag_scale if flag_scale is not None else meta_scale
    if s is not None and not s > 0:
        raise InputError(f"--scale {s}: must be > 0")
    return s


def prepare_map(arr: np.ndarray, width: int, height: int) -> tuple[np.ndarray, int]:
    """(map at ``width`` x ``height`` with invalid pixels = 0, count of invalid input pixels)."""
    a, n_bad = clean_map(arr)
    return resize_map(a, width, height), n_bad
