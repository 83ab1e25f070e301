"""Dispatch over the conversion methods for whole sequences (streaming, O(window) memory)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from tomgs_recon.enhance import baselines
from tomgs_recon.enhance.fieldscale import FieldscaleConfig, FieldscaleSequence, fieldscale
from tomgs_recon.enhance.shin import ShinConfig, shin_sequence

METHODS = ("fieldscale", "shin", "clahe", "minmax", "percentile", "fixed")


@dataclass
class EnhanceOptions:
    """Options of every method (each method reads the ones it needs)."""

    t_les: float = 100.0
    """Fieldscale T_LES: paper reproduction 100 (reference code default 400)"""
    iterations: int = 7
    """Fieldscale message-passing rounds (reference 7)"""
    gamma: float = 1.5
    """Fieldscale gamma (reference 1.5)"""
    clahe: bool = True
    """Fieldscale CLAHE 2.0 / 8x8 (paper reproduction: on)"""
    reference: bool = False
    """Fieldscale: reproduce the published code exactly (its quirks)"""
    per_frame: bool = False
    """Fieldscale: disable the sequence-mode field EMA (0.1 new / 0.9 old)"""
    window: int = 3
    """Shin: frames per window (ThermalMonoDepth default 3)"""
    bins: int = 30
    """Shin: histogram bins (--rearrange-bin 30)"""
    lo_pct: float = 1.0
    """percentile / fixed: low clip percentile"""
    hi_pct: float = 99.0
    """percentile / fixed: high clip percentile"""

    def fieldscale_config(self) -> FieldscaleConfig:
        return FieldscaleConfig(t_les=self.t_les, iterations=self.iterations, gamma=self.gamma,
                                clahe=self.clahe, reference=self.reference)


def _check(img: np.ndarray, i: int) -> np.ndarray:
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"enhance: frame {i} must be a 2-D uint8/uint16 array, got "
                         f"{img.dtype} {img.shape}")
    return img


class _Checked:
    def __init__(self, frames: Sequence[np.ndarray]):
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        return _check(self.frames[i], i)


class _Subset:
    """The frames at ``idx`` of an indexable sequence, as an indexable sequence."""

    def __init__(self, frames: Sequence[np.ndarray], idx: np.ndarray):
        self.frames, self.idx = frames, idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.frames[int(self.idx[i])]


def iter_enhance(frames: Sequence[np.ndarray], method: str = "fieldscale",
                 opts: EnhanceOptions | None = None, skip: Sequence[bool] | None = None) -> Iterator[np.ndarray]:
    """Yield the uint8 conversion of each frame of ``frames`` (any indexable with ``len``; frames
    are fetched on demand, so a lazy disk-backed sequence keeps memory at the window size).

    ``skip`` (bool per frame) marks dead frames: they never enter a method's temporal statistics
    (the other frames are converted exactly as if they were absent) and come out black."""
    if skip is not None and np.any(skip):
        skip = np.asarray(skip, bool)
        if len(skip) != len(frames):
            raise ValueError(f"enhance: {len(skip)} skip flags for {len(frames)} frames")
        keep = np.flatnonzero(~skip)
        shape = None
        it = iter_enhance(_Subset(frames, keep), method, opts) if len(keep) else iter(())
        for i in range(len(frames)):
            if skip[i]:
                if shape is None:
                    shape = _check(frames[i], i).shape
                yield np.zeros(shape, np.uint8)
            else:
                out = next(it)
                shape = out.shape
                yield out
        return
    opts = opts or EnhanceOptions()
    frames = _Checked(frames)
    n = len(frames)
    if method not in METHODS:
        raise ValueError(f"enhance: unknown method {method!r} (choose from {', '.join(METHODS)})")
    if method == "fieldscale":
        cfg = opts.fieldscale_config()
        if opts.per_frame:
            for i in range(n):
                yield fieldscale(frames[i], cfg)
        else:
            seq = FieldscaleSequence(cfg)
            for i in range(n):
                yield seq(frames[i])
    elif method == "shin":
        yield from shin_sequence(frames, ShinConfig(window=opts.window, bins=opts.bins))
    elif method == "fixed":
        lo, hi = baselines.sequence_percentile_range((frames[i] for i in range(n)), opts.lo_pct, opts.hi_pct)
        for i in range(n):
            yield baselines.fixed(frames[i], lo, hi)
    else:
        fn = {"clahe": baselines.naive_clahe, "minmax": baselines.minmax}.get(method)
        for i in range(n):
            img = frames[i]
            yield fn(img) if fn else baselines.percentile(img, opts.lo_pct, opts.hi_pct)


def enhance_sequence(frames_u16_list: Sequence[np.ndarray], method: str = "fieldscale",
                     **opts) -> list[np.ndarray]:
    """Convert a sequence of raw uint16 (or uint8) frames to uint8 with ``method``.

    ``opts`` are :class:`EnhanceOptions` fields (``t_les``, ``reference``, ``per_frame``, ``clahe``,
    ``gamma``, ``window``, ...). Fieldscale runs in sequence mode (field EMA) unless
    ``per_frame=True``."""
    bad = set(opts) - set(EnhanceOptions.__dataclass_fields__)
    if bad:
        raise ValueError(f"enhance: unknown option(s) {', '.join(sorted(bad))}")
    return list(iter_enhance(frames_u16_list, method, EnhanceOptions(**opts)))


class _Replaced:
    """``frames`` with the frames at the keys of ``replace`` swapped for its images."""

    def __init__(self, frames: Sequence[np.ndarray], replace: dict[int, np.ndarray]):
        self.frames, self.replace = frames, replace

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.replace[i] if i in self.replace else self.frames[i]


def enhance_replaced(frames: Sequence[np.ndarray], replace: dict[int, np.ndarray], method: str = "fieldscale",
                     opts: EnhanceOptions | None = None, skip: Sequence[bool] | None = None) -> dict[int, np.ndarray]:
    """The 8-bit conversion of the images in ``replace`` (frame index -> raw-like image, e.g. a
    rendered radiometric image in counts) as if they stood in the sequence in place of those frames.

    The method's temporal statistics (Fieldscale's field EMA, Shin's windows, a sequence range) then
    come from the other frames and the replacements, never from the replaced frames themselves: the
    enhancement of a held-out view's render sees no pixel of the held-out frame."""
    replace = {int(k): np.asarray(v) for k, v in replace.items()}
    out: dict[int, np.ndarray] = {}
    if not replace:
        return out
    last = max(replace)
    for i, img in enumerate(iter_enhance(_Replaced(frames, replace), method, opts, skip)):
        if i in replace:
            out[i] = img
        if i >= last:
            break
    return out
