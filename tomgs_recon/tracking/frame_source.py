"""Frames read on demand: a sequence of (H, W) images that behaves like an (N, H, W) array.

The tracker visits each frame a few times (the flat-frame check, the fixed-pattern sample, the
frontend, the trajectory filler) but needs only the factor graph's window and its keyframes at
once; holding every frame of an hour-long recording would need tens of GB. :class:`FrameSource`
calls ``load(i)`` when frame ``i`` is indexed and keeps the last ``cache`` frames, so memory
grows with the keyframes the consumer keeps, not with the frames. ``source[i]`` gives one frame,
``source[a:b]`` / ``source[int array]`` a stacked array of those frames only, ``subset(idx)`` and
``map(fn)`` further lazy sources. Pure: the loader the caller passes does any reading.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Sequence

import numpy as np


class FrameSource:
    """Lazy (N, H, W) frames: ``load(i)`` returns frame ``i`` (2-D array of ``shape`` and ``dtype``).

    ``loads`` counts the calls of ``load`` and ``peak_cached`` the most frames held at once
    (what tests check); ``cache`` frames (the most recent) are kept to serve repeated access."""

    def __init__(self, n: int, load: Callable[[int], np.ndarray], shape: tuple[int, int],
                 dtype=np.uint8, cache: int = 8):
        self._n, self._load = int(n), load
        self.frame_shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(dtype)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._size = max(1, int(cache))
        self.loads = 0
        self.peak_cached = 0

    @classmethod
    def from_array(cls, frames: np.ndarray, cache: int = 8) -> "FrameSource":
        """A source over frames already in memory (views of ``frames``, nothing copied)."""
        a = np.asarray(frames)
        return cls(len(a), lambda i: a[i], a.shape[1:], a.dtype, cache)

    # -- array-like surface ---------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return (self._n, *self.frame_shape)

    ndim = 3

    def __len__(self) -> int:
        return self._n

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """Every frame stacked (what ``np.asarray`` gives: for small sequences and tests)."""
        a = self[:]
        return a if dtype is None else a.astype(dtype)

    def __iter__(self):
        return (self.frame(i) for i in range(self._n))

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            return self.frame(int(key))
        if isinstance(key, slice):
            idx = range(*key.indices(self._n))
        else:
            idx = np.asarray(key)
            if idx.dtype == bool:
                idx = np.flatnonzero(idx)
        frames = [self.frame(int(i)) for i in idx]
        if not frames:
            return np.zeros((0, *self.frame_shape), self.dtype)
        return np.stack(frames)

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` (negative counts from the end), loaded and checked on first access."""
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"frame {i} of {self._n}")
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        img = np.asarray(self._load(i))
        self.loads += 1
        if img.shape != self.frame_shape or img.dtype != self.dtype:
            raise ValueError(f"frame {i}: {img.dtype} {img.shape}, expected {self.dtype} {self.frame_shape}")
        self._cache[i] = img
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        self.peak_cached = max(self.peak_cached, len(self._cache))
        return img

    # -- derived lazy sources -------------------------------------------------------------------
    def subset(self, indices: Sequence[int]) -> "FrameSource":
        """The frames ``indices`` (in that order) as a lazy source."""
        idx = np.asarray(indices)
        idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64)
        return FrameSource(len(idx), lambda k: self.frame(int(idx[k])), self.frame_shape, self.dtype,
                           self._size)

    def map(self, fn: Callable[[np.ndarray], np.ndarray], dtype=None, cache: int | None = None) -> "FrameSource":
        """``fn`` of every frame, applied on access (``dtype`` of the result; default this one's)."""
        return FrameSource(self._n, lambda i: fn(self.frame(i)), self.frame_shape,
                           self.dtype if dtype is None else dtype, self._size if cache is None else cache)


def frame_std(images) -> np.ndarray:
    """Standard deviation of each frame (N,), one frame in memory at a time for a source."""
    if isinstance(images, FrameSource):
        return np.array([float(f.reshape(-1).std()) for f in images])
    a = np.asarray(images)
    return a.reshape(len(a), -1).std(axis=1)


def static_pattern(images: FrameSource, sigma: float = 4.0, max_samples: int = 100,
                   min_frames: int = 20) -> np.ndarray | None:
    """:func:`~tomgs_recon.tracking.flow_operator.estimate_static_pattern` of a source, reading
    only the sampled frames; None when skipped."""
    from tomgs_recon.tracking.flow_operator import estimate_static_pattern

    return estimate_static_pattern(images.frame, len(images), sigma, max_samples, min_frames)


def remove_static_pattern_lazy(images: FrameSource, sigma: float = 4.0, max_samples: int = 100,
                               min_frames: int = 20) -> tuple[FrameSource, float]:
    """``remove_static_pattern`` for a source: (the corrected frames, computed on access, and the
    pattern's standard deviation, 0 when skipped); the same pixels as the in-memory version."""
    pattern = static_pattern(images, sigma, max_samples, min_frames)
    if pattern is None:
        return images, 0.0
    return images.map(lambda f: np.clip(f.astype(np.float32) - pattern, 0, 255).round().astype(np.uint8),
                      np.uint8), float(pattern.std())
