"""The mapping views' targets, decoded on demand: the mapper never holds every view at full size.

A :class:`ViewSource` gives view ``k``'s target image and its proxy depth and valid mask as numpy
arrays: from stacked arrays in memory (:meth:`ViewSource.from_arrays`, the ``train_map`` API), or
through loaders the stage gives (read from the workspace files; the file layouts stay in
``tomgs_formats``). :class:`MappingViews` turns them into what the mapper's steps use: the valid
mask with the proxy-depth, static-mask and support-view rules applied, torch tensors on the
mapper's device, and the 1/f coarse copies, keeping only the ``cache`` most recently used views
decoded (an LRU: the window's views and the recent random views are hits, so a step decodes at most
its random past view). The per-view median depth and the scene extent, which need every view once,
are computed at construction by streaming over the views (:func:`pooled_median`).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Iterable

import cv2
import numpy as np
import torch

from tomgs_recon.geometry.camera import PinholeCamera

DEFAULT_CACHE = 48
"""decoded views kept: the window (8) plus the recent random past and refinement views"""


@dataclass
class ViewSource:
    """``n`` mapping views of ``height`` x ``width`` pixels, each read on demand."""

    n: int
    height: int
    width: int
    image: Callable[[int], np.ndarray]
    """view k -> target image float32 [H, W] in [0, 1]"""
    depth: Callable[[int], tuple[np.ndarray, np.ndarray]]
    """view k -> (proxy depth float32 [H, W], 0 = none; valid bool [H, W])"""
    cache: int = DEFAULT_CACHE
    """decoded views the mapper keeps (LRU)"""

    @classmethod
    def from_arrays(cls, images, proxy, valid, cache: int = DEFAULT_CACHE) -> "ViewSource":
        """Stacked arrays [K, H, W] (held by the caller; rows are handed out without copies)."""
        img = np.asarray(images, np.float32)
        prox = np.asarray(proxy, np.float32)
        val = np.asarray(valid, bool)
        if img.ndim != 3 or prox.shape != img.shape or val.shape != img.shape:
            raise ValueError("train_map: images, T_cw, proxy_depth and valid must describe the same K keyframes")
        return cls(img.shape[0], img.shape[1], img.shape[2], img.__getitem__,
                   lambda k: (prox[k], val[k]), cache)


@dataclass
class View:
    """One view's training targets as tensors on the mapper's device."""

    img: torch.Tensor
    proxy: torch.Tensor
    valid: torch.Tensor


def pooled_median(chunks: Callable[[], Iterable[np.ndarray]]) -> float | None:
    """``np.median`` of the concatenation of the 1-D float32 arrays of positive values that
    ``chunks()`` yields (called twice), without holding them all: a histogram of the values' top 16
    bits (monotonic in the value for positive floats) finds the bins of the middle ranks, and only
    the values in those bins are kept. None when there are no values."""
    hist = np.zeros(1 << 16, np.int64)
    total = 0
    for a in chunks():
        hist += np.bincount(a.view(np.uint32) >> 16, minlength=1 << 16)
        total += a.size
    if total == 0:
        return None
    ranks = [(total - 1) // 2, total // 2]
    cum = np.cumsum(hist)
    bins = [int(np.searchsorted(cum, r, side="right")) for r in ranks]
    start = int(cum[bins[0] - 1]) if bins[0] > 0 else 0     # rank of the first value in bins[0]
    kept = []
    for a in chunks():
        top = a.view(np.uint32) >> 16
        kept.append(a[(top == bins[0]) | (top == bins[1])])
    vals = np.sort(np.concatenate(kept))
    return float(np.median(vals[[r - start for r in ranks]]))


class MappingViews:
    """The mapper's access to its views' targets (module docstring): full size and 1/``coarse``."""

    def __init__(self, source: ViewSource, support: np.ndarray, pixel_mask: np.ndarray | None,
                 coarse: int, cam: PinholeCamera, device):
        if (source.height, source.width) != (cam.height, cam.width):
            raise ValueError(f"images are {source.width}x{source.height} but the camera is "
                             f"{cam.width}x{cam.height}")
        self.src, self.n, self.device = source, source.n, device
        self.support = np.asarray(support, bool)
        self.pm_np = None if pixel_mask is None else np.asarray(pixel_mask, bool)
        self.pixel_mask = None if self.pm_np is None else torch.as_tensor(self.pm_np).to(device)
        self.factor = max(int(coarse), 1)
        self.coarse_cam = self.coarse_mask = None
        if self.factor > 1:
            self.coarse_cam = cam.resized(cam.width // self.factor, cam.height // self.factor)
            if self.pm_np is not None:
                self.coarse_mask = torch.as_tensor(cv2.resize(
                    self.pm_np.astype(np.uint8), (self.coarse_cam.width, self.coarse_cam.height),
                    interpolation=cv2.INTER_NEAREST) > 0).to(device)
        self.cache = max(int(source.cache), 1)
        self._lru: OrderedDict[int, dict] = OrderedDict()

    # --- statistics over every view (one streaming pass, two for the pooled median) ---------
    def depth_statistics(self) -> tuple[np.ndarray, float | None]:
        """(median valid proxy depth per view, 1.0 where none; median over the pooled valid
        depths of all non-support views or None): what ``scene_extent`` and the keyframe test use."""
        med = np.ones(self.n)
        real = [k for k in range(self.n) if not self.support[k]]
        passes = [0]

        def chunks():
            first = passes[0] == 0
            passes[0] += 1
            for k in real:
                p, v = self._depth(k)
                d = np.ascontiguousarray(p[v])
                if first and d.size:
                    med[k] = np.median(d)
                yield d

        return med, pooled_median(chunks)

    # --- one view -----------------------------------------------------------------------
    def _depth(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """View k's proxy depth and valid mask with the rules applied (proxy > 0, static mask,
        support views have none)."""
        p, v = self.src.depth(k)
        p = np.asarray(p, np.float32)
        if p.shape != (self.src.height, self.src.width) or np.shape(v) != p.shape:
            raise ValueError(f"view {k}: proxy depth / valid are not {self.src.width}x{self.src.height}")
        v = np.asarray(v, bool) & (p > 0)
        if self.pm_np is not None:
            v = v & self.pm_np
        if self.support[k]:
            v = np.zeros_like(v)
        return p, v

    def _entry(self, k: int) -> dict:
        e = self._lru.get(k)
        if e is not None:
            self._lru.move_to_end(k)
            return e
        while len(self._lru) >= self.cache:     # evict first: at most ``cache`` views decoded
            self._lru.popitem(last=False)
        img = np.asarray(self.src.image(k), np.float32)
        if img.shape != (self.src.height, self.src.width):
            raise ValueError(f"view {k}: image is {img.shape[1]}x{img.shape[0]}, the camera is "
                             f"{self.src.width}x{self.src.height}")
        p, v = self._depth(k)
        e = {"np": (img, p, v), "full": None, "coarse": None}
        self._lru[k] = e
        return e

    def arrays(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """View k's (image, proxy depth, valid) numpy arrays at full size."""
        return self._entry(k)["np"]

    def full(self, k: int) -> View:
        e = self._entry(k)
        if e["full"] is None:
            e["full"] = View(*(torch.as_tensor(a).to(self.device) for a in e["np"]))
        return e["full"]

    def coarse(self, k: int) -> View:
        """View k at 1/factor: area-averaged image, nearest proxy depth and valid mask."""
        e = self._entry(k)
        if e["coarse"] is None:
            img, p, v = e["np"]
            size = (self.coarse_cam.width, self.coarse_cam.height)
            ic = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            pc = cv2.resize(p, size, interpolation=cv2.INTER_NEAREST)
            vc = (cv2.resize(v.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0) & (pc > 0)
            e["coarse"] = View(*(torch.as_tensor(a).to(self.device) for a in (ic, pc, vc)))
        return e["coarse"]
