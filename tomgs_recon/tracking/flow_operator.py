"""The checkpoint-free ``flow`` update operator (default): dense optical flow between enhanced
8-bit frames, initialised from the current reprojection so it refines as poses and depths improve.

Per edge (i, j) the operator upsamples the reprojection flow of i's 1/8 grid to full resolution,
runs OpenCV DIS optical flow from I_i to I_j starting from it, and scores every pixel with

* photometric consistency after warping I_j back onto I_i with the flow,
* image-gradient strength of I_i (flow is unreliable in flat thermal regions),
* forward-backward consistency when the reverse edge (j, i) is estimated in the same step,
* the static mask (both ends) and occlusion / leaving the image.

The full-resolution flow is pooled to the grid by confidence-weighted averaging within each 8x8
block; the grid weight is the block's mean confidence in [0, 1] (the same range as DROID's
sigmoid confidences, so DROID's 0.001 BA weight scale applies unchanged). Flows are cached per
edge and re-estimated only when the reprojection moved by more than ``refine_thresh`` grid pixels.

Memory grows with the keyframes, not with the edges' full-resolution flows: per edge the cache
keeps what the update consumes (its reprojection start, grid target and weight); the dense flow
itself is needed again only as the reverse edge's forward-backward term, so at most
``flow_cache_mb`` of them stay (least recently used out) and an evicted one is recomputed from its
stored start, bit for bit the same (DIS is deterministic for given frames and start). Edges are
estimated and measured in batches of ``batch_edges`` (an edge with its reverse), so the global BA
over all keyframes never holds every edge's flow at once. Per frame the 8-bit image and DIS input
stay; the float32 blur and gradient of the confidence are rebuilt from the image when not among
the ``frame_cache`` most recently used (the same values).
"""
from __future__ import annotations

from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from tomgs_recon.tracking.operator import UpdateOperator, UpdateOut

_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}


@dataclass
class FlowOperatorConfig:
    """Parameters of the dense-flow operator (project values, tuned on simulated sequences)."""

    preset: str = "medium"
    """OpenCV DIS preset: ultrafast | fast | medium"""
    finest_scale: int = 1
    """DIS finest pyramid level (0 = full resolution, 1 = half)"""
    patch_size: int = 12
    """DIS patch size (px)"""
    patch_stride: int = 6
    """DIS patch stride (px)"""
    variational_iters: int = 5
    """DIS variational refinement iterations"""
    presmooth: float = 1.0
    """px: Gaussian blur of the frames before DIS (sensor noise)"""
    highpass_sigma: float = 5.0
    """px: DIS sees I - G_sigma * I (0 = off). Removes the camera-fixed low frequencies (vignetting bowl,
    smooth drift) that pull the flow towards zero (bench/RESULTS.md 'Parameter notes')"""
    highpass_gain: float = 2.0
    """gray-level gain of the high-passed frame around 128 (8-bit range)"""
    warp_init: bool = True
    """warp I_j by the reprojection and estimate the residual flow (else: DIS started from the reprojection
    flow)"""
    refine_thresh: float = 0.75
    """grid px the reprojection must move to re-estimate a cached flow"""
    photo_sigma: float = 12.0
    """gray levels: photometric error scale of the confidence"""
    grad_ref: float = 3.0
    """gray levels / px: gradient magnitude giving confidence 0.5"""
    fb_sigma: float = 0.7
    """px: forward-backward error scale of the confidence"""
    blur_sigma: float = 2.0
    """px: Gaussian pre-blur of the frames for the confidence terms"""
    border: int = 2
    """px: targets closer than this to the border get weight 0"""
    global_init: bool = True
    """phase-correlation translation as an alternative DIS start (see DenseFlow.shifted_init): DIS alone
    fails beyond ~20-25 px at 320x256 (bench/RESULTS.md 'Parameter notes')"""
    global_min_response: float = 0.1
    """phase-correlation peak below this: no alternative start"""
    global_min_shift: float = 3.0
    """px: a residual global shift below this is left to DIS"""
    motion_extrapolate: bool = True
    """the motion filter's chained DIS start is also tried scaled by the frames since the keyframe
    (FlowOperator.frame_motion)"""
    threads: int = 2
    """edges estimated concurrently (Python threads, one DIS instance each; OpenCV releases the GIL).
    Results do not depend on it: every edge's flow is computed on its own"""
    flow_cache_mb: float = 64.0
    """MB of full-resolution edge flows kept between updates (the reverse edges' forward-backward term);
    an evicted flow is recomputed from its stored start when needed again (same values, more DIS calls)"""
    batch_edges: int = 64
    """edges estimated and then measured together within one update (an edge with its reverse): bounds
    the full-resolution flows alive at once. Results do not depend on it"""
    frame_cache: int = 32
    """frames whose float32 blur and gradient (the confidence inputs) are kept; others are rebuilt from the
    8-bit image when needed (same values). The frontend window needs ~25"""


def _pool(x: np.ndarray, h: int, w: int) -> np.ndarray:
    """Sum over 8x8 blocks of the top-left (8h, 8w) region: (H, W, ...) -> (h, w, ...)."""
    x = x[: 8 * h, : 8 * w]
    return x.reshape((h, 8, w, 8) + x.shape[2:]).sum(axis=(1, 3))


_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _pixel_grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Cached float32 pixel coordinates (yy, xx) of an (H, W) image (read-only)."""
    g = _GRIDS.get((H, W))
    if g is None:
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        yy.setflags(write=False)
        xx.setflags(write=False)
        g = _GRIDS[(H, W)] = (yy, xx)
    return g


def estimate_static_pattern(frame_at, n: int, sigma: float = 4.0, max_samples: int = 100,
                            min_frames: int = 20) -> np.ndarray | None:
    """The camera-fixed pattern (microbolometer FPN: column stripes, pixel offsets) of ``n`` 8-bit
    frames, ``frame_at(i)`` the i-th: the temporal median of each frame's high-pass
    ``I - G_sigma * I`` over up to ``max_samples`` evenly spaced frames (only those are read). A
    moving camera averages the scene out of the median while the sensor pattern stays; left in, the
    pattern pulls the flow towards zero. None when skipped (too few frames or ``sigma`` <= 0)."""
    if n < min_frames or sigma <= 0:
        return None
    idx = np.linspace(0, n - 1, min(n, max_samples)).round().astype(int)
    hp = np.stack([f - cv2.GaussianBlur(f, (0, 0), sigma)
                   for f in (np.asarray(frame_at(int(i))).astype(np.float32) for i in idx)])
    return np.median(hp, axis=0)


def remove_static_pattern(images: np.ndarray, sigma: float = 4.0, max_samples: int = 100,
                          min_frames: int = 20) -> tuple[np.ndarray, float]:
    """Frames (N, H, W) 8-bit with :func:`estimate_static_pattern` subtracted, and the pattern's
    standard deviation (0 when skipped)."""
    pattern = estimate_static_pattern(images.__getitem__, len(images), sigma, max_samples, min_frames)
    if pattern is None:
        return images, 0.0
    out = np.clip(images.astype(np.float32) - pattern[None], 0, 255).round().astype(np.uint8)
    return out, float(pattern.std())


_WINDOWS: dict[tuple[int, int], np.ndarray] = {}


def _hanning(size: tuple[int, int]) -> np.ndarray:
    """Cached float32 Hanning window of ``size`` = (width, height)."""
    win = _WINDOWS.get(size)
    if win is None:
        win = _WINDOWS[size] = cv2.createHanningWindow(size, cv2.CV_32F)
    return win


def _warp(b: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``b`` sampled at x + flow(x) (bilinear, borders replicated)."""
    H, W = flow.shape[:2]
    yy, xx = _pixel_grid(H, W)
    return cv2.remap(b, xx + flow[..., 0], yy + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


class DenseFlow:
    """DIS flow + per-pixel confidence for pairs of 8-bit frames (pure arrays in, arrays out)."""

    def __init__(self, cfg: FlowOperatorConfig):
        self.cfg = cfg
        self.dis = cv2.DISOpticalFlow_create(_PRESETS[cfg.preset])
        self.dis.setFinestScale(int(cfg.finest_scale))
        self.dis.setVariationalRefinementIterations(int(cfg.variational_iters))
        self.dis.setPatchSize(int(cfg.patch_size))
        self.dis.setPatchStride(int(cfg.patch_stride))
        self.dis.setUseSpatialPropagation(True)

    def prepare(self, img: np.ndarray) -> np.ndarray:
        """The DIS input for a frame: pre-smoothed, high-passed (``highpass_sigma``), 8-bit."""
        cfg = self.cfg
        img = np.ascontiguousarray(img, dtype=np.uint8)
        if cfg.highpass_sigma <= 0:
            return cv2.GaussianBlur(img, (0, 0), cfg.presmooth) if cfg.presmooth > 0 else img
        f = img.astype(np.float32)
        if cfg.presmooth > 0:
            f = cv2.GaussianBlur(f, (0, 0), cfg.presmooth)
        f = f - cv2.GaussianBlur(f, (0, 0), cfg.highpass_sigma)
        return np.clip(128.0 + cfg.highpass_gain * f, 0, 255).round().astype(np.uint8)

    def flow(self, a: np.ndarray, b: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """Flow (H, W, 2) float32 taking pixels of ``a`` to ``b`` (from ``init``, default zero).

        The initial flow is always passed explicitly: OpenCV's DIS keeps the initial flow of its
        last call that had one in internal buffers and reuses it when ``calc`` is given none, so a
        call without one would start from an unrelated earlier flow (e.g. the motion filter's) and
        its result would depend on the call history (measured: up to 12 px on the same pair)."""
        if init is None:
            f = np.zeros(a.shape + (2,), np.float32)
        else:
            f = np.ascontiguousarray(init, dtype=np.float32).copy()
        return self.dis.calc(a, b, f)

    def global_shift(self, a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
        """Global translation (dx, dy) in px taking ``a`` to ``b`` and its phase-correlation peak
        response in [0, 1] (half resolution, Hanning window; ~0.6 ms at 320x256)."""
        H, W = a.shape
        size = (max(W // 2, 8), max(H // 2, 8))
        A = cv2.resize(a, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        B = cv2.resize(b, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        win = _hanning(size)
        (dx, dy), resp = cv2.phaseCorrelate(A - A.mean(), B - B.mean(), win)
        return float(dx) * W / size[0], float(dy) * H / size[1], float(resp)

    def shifted_init(self, a: np.ndarray, b: np.ndarray, init: np.ndarray,
                     warped: np.ndarray | None = None) -> np.ndarray | None:
        """``init`` plus the global translation left between ``a`` and ``b`` warped back by it,
        or None when that translation is small or unreliable (``global_min_shift``,
        ``global_min_response``). Gives DIS a start within its reach after large motion or a
        poor pose guess; callers keep whichever start has the lower photometric error."""
        cfg = self.cfg
        if not cfg.global_init:
            return None
        if warped is None:
            warped = _warp(b, init)
        dx, dy, resp = self.global_shift(a, warped)
        if resp < cfg.global_min_response or np.hypot(dx, dy) < cfg.global_min_shift:
            return None
        out = init.copy()
        out[..., 0] += dx
        out[..., 1] += dy
        return out

    @staticmethod
    def photometric_error(a: np.ndarray, b: np.ndarray, flow: np.ndarray,
                          warped: np.ndarray | None = None) -> float:
        """Mean absolute difference between ``a`` and ``b`` sampled along ``flow`` over the pixels
        whose target lies inside ``b`` (inf when fewer than 10 % do); ``warped`` is
        ``_warp(b, flow)`` when the caller already has it."""
        H, W = a.shape
        yy, xx = _pixel_grid(H, W)
        mx, my = xx + flow[..., 0], yy + flow[..., 1]
        inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
        if inside.mean() < 0.1:
            return float("inf")
        wb = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) if warped is None else warped
        return float(np.abs(a.astype(np.float32) - wb.astype(np.float32))[inside].mean())

    def _start(self, a: np.ndarray, b: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(start flow, ``b`` warped by it): ``init`` or, when :meth:`shifted_init` offers one with
        a lower :meth:`photometric_error`, the shifted start. Each warp is computed once."""
        warped = _warp(b, init)
        alt = self.shifted_init(a, b, init, warped)
        if alt is not None:
            warped_alt = _warp(b, alt)
            if self.photometric_error(a, b, alt, warped_alt) < self.photometric_error(a, b, init, warped):
                return alt, warped_alt
        return init, warped

    def robust_flow(self, a: np.ndarray, b: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """:meth:`flow` from ``init`` or, when :meth:`shifted_init` offers one and its
        :meth:`photometric_error` is lower, from the shifted start (one DIS run either way)."""
        if init is None:
            init = np.zeros(a.shape + (2,), np.float32)
        return self.flow(a, b, self._start(a, b, init)[0])

    def residual_flow(self, a: np.ndarray, b: np.ndarray, init: np.ndarray) -> np.ndarray:
        """Flow a -> b as ``init`` composed with the residual flow between ``a`` and ``b`` warped
        back by ``init``: f(x) = r(x) + init(x + r(x)). Anything fixed to the sensor (pattern
        noise) no longer sits at zero residual, so it stops pulling the flow towards zero. When
        :meth:`shifted_init` offers a shifted start with a lower photometric error, ``init`` is
        replaced by it (one DIS run either way)."""
        return self._residual_flow(a, *self._start(a, b, init))

    def _residual_flow(self, a: np.ndarray, init: np.ndarray, warped: np.ndarray) -> np.ndarray:
        """``init`` composed with the DIS flow from ``a`` to ``warped`` = ``_warp(b, init)``."""
        H, W = a.shape
        yy, xx = _pixel_grid(H, W)
        r = self.flow(a, warped)
        mx, my = xx + r[..., 0], yy + r[..., 1]
        ix = cv2.remap(init[..., 0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        iy = cv2.remap(init[..., 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.stack([r[..., 0] + ix, r[..., 1] + iy], -1).astype(np.float32)

    @staticmethod
    def blurred(img: np.ndarray, sigma: float) -> np.ndarray:
        """Float32 Gaussian pre-blur of a frame (the confidence terms' input)."""
        return cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma) if sigma > 0 else img.astype(np.float32)

    @staticmethod
    def gradient_magnitude(img: np.ndarray, sigma: float, blurred: np.ndarray | None = None) -> np.ndarray:
        g = DenseFlow.blurred(img, sigma) if blurred is None else blurred
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        return np.sqrt(gx * gx + gy * gy)

    def confidence(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray, grad_a: np.ndarray,
                   mask_a: np.ndarray | None, mask_b: np.ndarray | None,
                   back: np.ndarray | None = None,
                   blurred: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Per-pixel confidence (H, W) in [0, 1] of ``flow`` from ``a`` to ``b``; ``blurred``:
        the frames' :meth:`blurred` images when the caller caches them."""
        cfg = self.cfg
        H, W = a.shape
        yy, xx = _pixel_grid(H, W)
        mx = xx + flow[..., 0]
        my = yy + flow[..., 1]
        inside = ((mx >= cfg.border) & (mx <= W - 1 - cfg.border) & (my >= cfg.border)
                  & (my <= H - 1 - cfg.border)).astype(np.float32)
        if blurred is None:
            fa, fb = self.blurred(a, cfg.blur_sigma), self.blurred(b, cfg.blur_sigma)
        else:
            fa, fb = blurred
        warped = cv2.remap(fb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        photo = np.exp(-((fa - warped) / cfg.photo_sigma) ** 2)
        g2 = grad_a * grad_a
        grad = g2 / (g2 + cfg.grad_ref ** 2)
        c = inside * photo * grad
        if back is not None:
            bx = cv2.remap(back[..., 0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            by = cv2.remap(back[..., 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            err2 = (flow[..., 0] + bx) ** 2 + (flow[..., 1] + by) ** 2
            c = c * np.exp(-err2 / cfg.fb_sigma ** 2)
        if mask_a is not None:
            c = c * (mask_a > 0)
        if mask_b is not None:
            mb = cv2.remap((mask_b > 0).astype(np.float32), mx, my, cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            c = c * mb
        return c.astype(np.float32)


def pool_to_grid(flow: np.ndarray, conf: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-weighted 8x8 block average of a full-resolution flow.

    Returns the grid target coordinates (h, w, 2) (cell centre + mean flow / 8) and the grid
    confidence (h, w) = mean pixel confidence of the block.
    """
    from tomgs_recon.tracking.kernels import pool_flow

    if flow.dtype == np.float32 and conf.dtype == np.float32 and flow.ndim == 3 and flow.shape[2] == 2:
        wsum, fsum = pool_flow(flow, conf, h, w)
    else:
        wsum = _pool(conf, h, w)
        fsum = _pool(flow * conf[..., None], h, w)
    fmean = fsum / np.maximum(wsum, 1e-9)[..., None]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    target = np.stack([xx, yy], -1) + fmean / 8.0
    return target.astype(np.float32), (wsum / 64.0).astype(np.float32)


def grid_flow_to_full(coords1: np.ndarray, H: int, W: int) -> np.ndarray:
    """Upsample a grid reprojection (h, w, 2) to a full-resolution flow (H, W, 2) in pixels."""
    h, w = coords1.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    fg = (coords1 - np.stack([xx, yy], -1)).astype(np.float32) * 8.0
    full = cv2.resize(fg, (8 * w, 8 * h), interpolation=cv2.INTER_LINEAR)
    if full.shape[0] != H or full.shape[1] != W:
        full = cv2.copyMakeBorder(full, 0, H - 8 * h, 0, W - 8 * w, cv2.BORDER_REPLICATE)
    return full


class FlowOperator(UpdateOperator):
    """Dense-flow update operator (see module docstring)."""

    name = "flow"

    def __init__(self, cfg: FlowOperatorConfig | None = None):
        self.cfg = cfg or FlowOperatorConfig()
        self.engine = DenseFlow(self.cfg)
        self.images: dict[int, np.ndarray] = {}     # frame id -> 8-bit image
        self.inputs: dict[int, np.ndarray] = {}     # frame id -> DIS input (8-bit)
        self.mask: np.ndarray | None = None
        # edge -> {"init": reprojection start (h, w, 2), "target", "weight"}: what the update reads
        self.cache: dict[tuple[int, int], dict] = {}
        # edge -> full-resolution flow (H, W, 2), least recently used first, up to flow_cache_mb
        self.flows: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        # frame id -> (blur, gradient magnitude), least recently used first, up to frame_cache
        self._conf_in: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.flow_calls = 0
        self.flow_recomputed = 0
        self._pool: ThreadPoolExecutor | None = None
        self._engines = [self.engine]

    def _map(self, fn, items: list) -> list:
        """``[fn(engine, item) for item in items]``, split over ``cfg.threads`` threads in fixed
        contiguous chunks, each chunk with its own DIS engine (same results as sequential)."""
        n = min(max(1, int(self.cfg.threads)), len(items))
        if n <= 1:
            return [fn(self.engine, it) for it in items]
        while len(self._engines) < n:
            self._engines.append(DenseFlow(self.cfg))
        if self._pool is None or self._pool._max_workers < n:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
            self._pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="tio-flow")
        bounds = np.linspace(0, len(items), n + 1).round().astype(int)

        def run(k):
            eng = self._engines[k]
            return [fn(eng, it) for it in items[bounds[k]:bounds[k + 1]]]

        return [r for part in self._pool.map(run, range(n)) for r in part]

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    def add_frames(self, ids, images_u8, mask=None) -> None:
        if mask is not None:
            self.mask = np.asarray(mask)
        for k, img in zip(ids, images_u8):
            img = np.ascontiguousarray(img, dtype=np.uint8)
            self.images[int(k)] = img
            self.inputs[int(k)] = self.engine.prepare(img)
            self._conf_in.pop(int(k), None)

    def remove_frames(self, ids) -> None:
        ids = {int(k) for k in ids}
        for k in ids:
            self.images.pop(k, None)
            self.inputs.pop(k, None)
            self._conf_in.pop(k, None)
        for key in [e for e in self.cache if e[0] in ids or e[1] in ids]:
            del self.cache[key]
        for key in [e for e in self.flows if e[0] in ids or e[1] in ids]:
            del self.flows[key]

    def reset_edges(self, ii, jj) -> None:
        for i, j in zip(ii.tolist(), jj.tolist()):
            self.cache.pop((int(i), int(j)), None)
            self.flows.pop((int(i), int(j)), None)

    def memory(self) -> dict[str, int]:
        """Bytes of array data the operator holds: per frame (``frames``: images and DIS inputs;
        ``frame_cache``: the cached blurs and gradients) and per edge (``edges``: the cache's
        starts, targets and weights; ``flows``: the full-resolution flows kept)."""
        return {"frames": sum(a.nbytes for d in (self.images, self.inputs) for a in d.values()),
                "frame_cache": sum(b.nbytes + g.nbytes for b, g in self._conf_in.values()),
                "edges": sum(a.nbytes for c in self.cache.values() for a in c.values()),
                "flows": sum(f.nbytes for f in self.flows.values())}

    # --- per-frame confidence inputs ---------------------------------------------------------
    def _blur_grad(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``k``'s float32 blur and gradient magnitude (the confidence inputs)."""
        b = DenseFlow.blurred(self.images[k], self.cfg.blur_sigma)
        return b, DenseFlow.gradient_magnitude(self.images[k], self.cfg.blur_sigma, b)

    def _conf_inputs(self, ids) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """(blur, gradient) of frames ``ids`` from the frame cache, the missing ones rebuilt (in
        parallel); the cache then keeps the ``frame_cache`` most recently used."""
        ids = list(dict.fromkeys(int(k) for k in ids))
        miss = [k for k in ids if k not in self._conf_in]
        for k, bg in zip(miss, self._map(lambda eng, k: self._blur_grad(k), miss)):
            self._conf_in[k] = bg
        out = {}
        for k in ids:
            self._conf_in.move_to_end(k)
            out[k] = self._conf_in[k]
        while len(self._conf_in) > max(1, int(self.cfg.frame_cache)):
            self._conf_in.popitem(last=False)
        return out

    # --- edges -------------------------------------------------------------------------------
    def _flow(self, i: int, j: int, c1: np.ndarray, engine: DenseFlow | None = None) -> np.ndarray:
        """Full-resolution flow of edge (i, j) from the reprojection ``c1`` (h, w, 2): a pure
        function of the two frames and ``c1``, so a recomputation gives the same array."""
        engine = engine or self.engine
        a, b = self.inputs[i], self.inputs[j]
        H, W = a.shape
        init = grid_flow_to_full(c1, H, W)
        if self.cfg.warp_init:
            return engine.residual_flow(a, b, init)
        return engine.robust_flow(a, b, init)

    def _measure(self, engine: DenseFlow, i: int, j: int, flow: np.ndarray, back: np.ndarray | None,
                 conf_in: dict, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """Grid target and weight of edge (i, j)'s ``flow`` (``back``: the reverse edge's flow)."""
        (blur_i, grad_i), (blur_j, _) = conf_in[i], conf_in[j]
        conf = engine.confidence(self.images[i], self.images[j], flow, grad_i, self.mask, self.mask,
                                 back, (blur_i, blur_j))
        return pool_to_grid(flow, conf, h, w)

    def _batches(self, keys: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
        """``keys`` ordered by frame pair and cut into batches of about ``batch_edges``, an edge
        and its reverse always in the same batch."""
        keys = sorted(keys, key=lambda k: (min(k), max(k), k))
        size = max(1, int(self.cfg.batch_edges))
        out: list[list[tuple[int, int]]] = []
        for k in keys:
            if out and (len(out[-1]) < size or {k[0], k[1]} == set(out[-1][-1])):
                out[-1].append(k)
            else:
                out.append([k])
        return out

    def _trim_flows(self) -> None:
        budget = float(self.cfg.flow_cache_mb) * 2 ** 20
        held = sum(f.nbytes for f in self.flows.values())
        while self.flows and held > budget:
            held -= self.flows.popitem(last=False)[1].nbytes

    def step(self, ii, jj, coords1) -> UpdateOut:
        E = ii.numel()
        h, w = coords1.shape[1:3]
        c1_all = coords1.detach().cpu().numpy().astype(np.float32)
        pairs = [(int(a), int(b)) for a, b in zip(ii.tolist(), jj.tolist())]
        todo: dict[tuple[int, int], int] = {}        # edge -> row of its reprojection
        for e, (i, j) in enumerate(pairs):
            c = self.cache.get((i, j))
            move = np.inf if c is None or "target" not in c else float(np.abs(c["init"] - c1_all[e]).mean())
            if move > self.cfg.refine_thresh and (i, j) not in todo:
                todo[(i, j)] = e
        for batch in self._batches(list(todo)):
            flows = self._map(lambda eng, k: self._flow(k[0], k[1], c1_all[todo[k]], eng), batch)
            self.flow_calls += len(batch)
            for k, f in zip(batch, flows):
                self.cache[k] = {"init": c1_all[todo[k]].copy()}
                self.flows[k] = f
                self.flows.move_to_end(k)
            # the confidences read the reverse edge's flow: this update's when it was re-estimated
            # (same batch), else its cached one, recomputed from its start when evicted
            rev = [(j, i) for i, j in batch if (j, i) in self.cache and (j, i) not in self.flows]
            rev = list(dict.fromkeys(rev))
            redo = self._map(lambda eng, k: self._flow(k[0], k[1], self.cache[k]["init"], eng), rev)
            self.flow_recomputed += len(rev)
            for k, f in zip(rev, redo):
                self.flows[k] = f
            for i, j in batch:
                if (j, i) in self.flows:
                    self.flows.move_to_end((j, i))
            conf_in = self._conf_inputs([f for k in batch for f in k])
            out = self._map(lambda eng, k: self._measure(eng, k[0], k[1], self.flows[k],
                                                         self.flows.get((k[1], k[0])), conf_in, h, w), batch)
            for k, (tgt, wgt) in zip(batch, out):
                self.cache[k]["target"], self.cache[k]["weight"] = tgt, wgt
            self._trim_flows()
        tgt = np.zeros((E, h, w, 2), np.float32)
        wgt = np.zeros((E, h, w), np.float32)
        for e, (i, j) in enumerate(pairs):
            c = self.cache[(i, j)]
            tgt[e] = c["target"]
            wgt[e] = c["weight"]
        target = torch.from_numpy(tgt)
        weight = torch.from_numpy(np.repeat(wgt[..., None], 2, axis=-1))
        return UpdateOut(target=target, weight=weight, eta=None)

    def frame_motion(self, a_id: int, img_b: np.ndarray) -> float:
        """Mean flow magnitude (grid pixels) from registered frame ``a_id`` to image ``img_b``,
        averaged over textured pixels (the motion filter's distance). Consecutive calls against
        the same keyframe start from the previous call's flow, so growing motion is followed."""
        a = self.inputs[a_id]
        b = self.engine.prepare(img_b)
        ref = getattr(self, "_motion_ref", None)
        n = getattr(self, "_motion_calls", 0) + 1 if ref is not None and ref[0] == a_id else 1
        init = ref[1] if n > 1 else None
        if init is not None and self.cfg.motion_extrapolate:
            # the flow grows about linearly with the frames since the keyframe; DIS from the last
            # flow alone loses fast expansion (forward driving: 1.2 grid px measured at 3.0 px
            # real two frames after the keyframe, 1.9 at 19 px five frames later)
            ext = init * np.float32(n / (n - 1))
            if self.engine.photometric_error(a, b, ext) < self.engine.photometric_error(a, b, init):
                init = ext
        f = self.engine.robust_flow(a, b, init)
        self._motion_ref = (a_id, f)   # chained: the next frame starts from this flow
        self._motion_calls = n
        self._motion_img = np.ascontiguousarray(img_b, dtype=np.uint8)
        self.flow_calls += 1
        g = self._conf_inputs([a_id])[a_id][1]
        wt = (g * g) / (g * g + self.cfg.grad_ref ** 2)
        if self.mask is not None:
            wt = wt * (self.mask > 0)
        s = float(wt.sum())
        if s < 1e-6:
            return 0.0
        return float((np.linalg.norm(f, axis=-1) * wt).sum() / s) / 8.0

    def motion_target(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The last :meth:`frame_motion` flow with its confidence, pooled to the grid."""
        ref = getattr(self, "_motion_ref", None)
        img_b = getattr(self, "_motion_img", None)
        if ref is None or img_b is None or ref[0] not in self.images:
            return None
        a_id, f = ref
        eng = self.engine
        blur_a, grad_a = self._conf_inputs([a_id])[a_id]
        conf = eng.confidence(self.images[a_id], img_b, f, grad_a, self.mask, self.mask,
                              None, (blur_a, DenseFlow.blurred(img_b, self.cfg.blur_sigma)))
        target, weight = pool_to_grid(f, conf, h, w)
        return torch.from_numpy(target), torch.from_numpy(weight)
