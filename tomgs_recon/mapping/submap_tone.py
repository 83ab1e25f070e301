"""Submap tone: the submaps brought into one gray tone before the merge.

A mapper centres its per-frame appearance terms over the views it maps (``mapping/appearance.py``):
the mean gain and offset over its frames is the identity, so its Gaussians carry the mean tone of
those frames. Submaps map different sets of frames, so two submaps that fit the same frame give the
same surface different gray values: on a frame ``k`` both mapped, ``(1 + a^s_k) G_s + b^s_k`` and
``(1 + a^r_k) G_r + b^r_k`` both match it. Merged as they are, a held-out view shows Gaussians of
several submaps through the terms of one, and every submap but that one is off in tone.

The fix is one affine map per submap (the only ambiguity the centring leaves: a uniform change of
all frames' gain and offset is exactly a change of the map's gray):

* **Fit** (:func:`fit_tones`): each submap ``s`` is rendered alone (its own Gaussians, no
  appearance) on the frames it shares with another submap ``r``; the pixels both renders cover
  give samples ``(x, y) = (G_s, G_r)``. Per submap a gain ``g_s`` and offset ``o_s`` minimise
  ``sum (g_s x + o_s - g_r y - o_r)^2`` over every overlapping pair at once (a chain of overlaps
  and a loop alike), with the first submap held at the identity and Huber weights (IRLS) so a
  surface one submap resolved badly does not pull the fit.
* **Apply** (:func:`apply_tone`): ``gray' = g gray + o`` on the Gaussians and the inverse folded
  into that submap's per-frame terms (:func:`fold_terms`): with ``gray = (gray' - o) / g``,
  ``(1 + a) gray + b = ((1 + a) / g) gray' + b - (1 + a) o / g``, so ``a' = (1 + a) / g - 1`` and
  ``b' = b - (1 + a) o / g``, per grid cell. Bilinear interpolation of the cells has weights that
  sum to one, so the fold is exact at every pixel: each submap's renders of its own frames are
  unchanged (up to the [0, 1] clip of the gray), and every submap's terms now map the one common
  tone to its frames. With a camera-fixed sensor field (radiometric maps, applied before the
  per-frame terms) the fold goes into the field, which has the same form.
* **Refit** (:func:`fit_terms`): a global affine leaves what the per-frame *grids* absorbed. An
  8-bit frame's local tone mapping is split between the grids and the map differently in each
  submap (``mapping/appearance.py``: the grids make the map tone-neutral), so the same surface
  still differs locally between submaps, and a frame's terms, fitted to its owner's Gaussians,
  suit the merged Gaussians only where its owner's are the ones in view. So with the merged map
  fixed, each mapping frame's terms are fitted again to that frame's image: the map is linear in
  the grid values (bilinear weights), so this is one small linear least-squares problem per frame
  (an L2 fit, as PSNR scores), with a weak pull towards the frame's merged terms so that cells
  without data keep them. A held-out view then interpolates terms that all see the merged map.
* **Re-centre** (:func:`recentre`): the merged terms are centred again (mean gain and offset the
  identity, as the mapper leaves a single map), by the same fold applied to the whole merged map.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.sparse as sp
import torch

from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.mapping.gaussians import activated_arrays
from tomgs_recon.mapping.raster import rasterize


@dataclass
class ToneConfig:
    """How the submaps' tones are aligned before the merge (module docstring)."""

    enabled: bool = True
    """bring the submaps into one tone at all (off: each submap keeps its own tone and terms)"""
    align: bool = True
    """fit and apply one gain/offset per submap (the Fit and Apply steps)"""
    max_views: int = 8
    """shared frames rendered per pair of submaps, evenly spaced in time (more add time, little else)"""
    scale: float = 0.5
    """render size relative to the camera (tone is smooth; half size renders 4x faster)"""
    alpha_min: float = 0.95
    """a pixel is a sample when both submaps' renders are at least this opaque there"""
    huber: float = 1.345
    """Huber threshold in robust standard deviations (1.4826 MAD) of the residuals"""
    iterations: int = 4
    """IRLS rounds of the joint least squares"""
    refit: bool = True
    """fit every mapping frame's terms again to the merged map (the Refit step)"""
    refit_prior: float = 0.001
    """Refit: pull towards the frame's merged terms, as a fraction of one cell's pixel count (cells the
    frame covers are set by their pixels, cells it does not keep their terms)"""


@dataclass
class ToneFit:
    """Per-submap affine tone maps and what they did to the shared frames."""

    gain: np.ndarray
    """[S] g_s (gray' = g_s gray + o_s)"""
    offset: np.ndarray
    """[S] o_s"""
    pairs: list[dict] = field(default_factory=list)
    """per overlapping pair: submaps a, b, shared frames, samples, mean gray difference b - a and its RMS
    before and after the alignment"""


def render_gray(arrays: dict, T_cw: np.ndarray, cam: PinholeCamera, backend: str = "auto"
                ) -> tuple[np.ndarray, np.ndarray]:
    """(gray [V,H,W], alpha [V,H,W]) float32 of PLY arrays (``GaussianModel.to_ply_arrays`` names)
    rendered alone, without appearance terms, at the poses ``T_cw`` [V,4,4]."""
    splats = activated_arrays(arrays)
    K = torch.from_numpy(np.asarray(cam.K, np.float32))
    gs, als = [], []
    with torch.no_grad():
        for T in np.asarray(T_cw):
            out = rasterize(splats["means"], splats["quats"], splats["scales"], splats["opacities"], splats["gray"],
                            torch.from_numpy(np.asarray(T, np.float32)), K, cam.width, cam.height, backend=backend)
            gs.append(out.gray.cpu().numpy())
            als.append(out.alpha.cpu().numpy())
    shape = (0, cam.height, cam.width)
    return (np.stack(gs).astype(np.float32) if gs else np.zeros(shape, np.float32),
            np.stack(als).astype(np.float32) if als else np.zeros(shape, np.float32))


def _spread(frames: list[int], n: int) -> list[int]:
    """At most ``n`` of the sorted ``frames``, evenly spaced (first and last included)."""
    if len(frames) <= n:
        return list(frames)
    return [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))]


def shared_samples(frames: list[list[int]], render, cfg: ToneConfig, mask: np.ndarray | None = None
                   ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]]:
    """Per pair (a, b) of submaps with frames in common: samples (x = G_a, y = G_b) of the pixels both
    renders cover (and ``mask``, at render size, allows) and the number of shared frames rendered.
    ``frames[s]`` are the frames submap ``s`` mapped; ``render(s, frame_list) -> (gray, alpha)``
    renders submap ``s`` alone on them (each submap is rendered once per frame it needs)."""
    n = len(frames)
    pairs = {}
    need: dict[int, set[int]] = {s: set() for s in range(n)}
    for a in range(n):
        for b in range(a + 1, n):
            common = _spread(sorted(set(frames[a]) & set(frames[b])), cfg.max_views)
            if common:
                pairs[(a, b)] = common
                need[a].update(common)
                need[b].update(common)
    renders: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
    for s, fs in need.items():
        fs = sorted(fs)
        g, al = render(s, fs) if fs else (np.zeros(0), np.zeros(0))
        renders[s] = {f: (g[i], al[i]) for i, f in enumerate(fs)}
    out = {}
    for (a, b), common in pairs.items():
        xs, ys = [], []
        for f in common:
            (ga, aa), (gb, ab) = renders[a][f], renders[b][f]
            ok = (aa >= cfg.alpha_min) & (ab >= cfg.alpha_min)
            if mask is not None:
                ok &= mask
            # the renders hold gray blended over a black background: unblend so a pixel at
            # alpha 0.95 compares surface tone, not coverage
            xs.append(ga[ok] / aa[ok])
            ys.append(gb[ok] / ab[ok])
        x, y = np.concatenate(xs).astype(np.float64), np.concatenate(ys).astype(np.float64)
        if len(x):
            out[(a, b)] = (x, y, len(common))
    return out


def fit_tones(samples: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]], n: int,
              cfg: ToneConfig | None = None) -> ToneFit:
    """Gain and offset per submap (``n`` of them) from :func:`shared_samples` (module docstring).
    Submap 0 is held at the identity; a submap that shares no samples with the others keeps the
    identity (a weak pull towards it makes the system well posed whatever the overlaps)."""
    cfg = cfg or ToneConfig()
    theta = np.tile([1.0, 0.0], n)               # (g_0, o_0, g_1, o_1, ...)
    weights = {p: np.ones(len(s[0])) for p, s in samples.items()}
    total = max(sum(len(s[0]) for s in samples.values()), 1)
    for _ in range(max(cfg.iterations, 1)):
        A = np.zeros((2 * n, 2 * n))
        for (a, b), (x, y, _) in samples.items():
            w = weights[(a, b)]
            sw, sx, sy = w.sum(), (w * x).sum(), (w * y).sum()
            sxx, syy, sxy = (w * x * x).sum(), (w * y * y).sum(), (w * x * y).sum()
            ga, oa, gb, ob = 2 * a, 2 * a + 1, 2 * b, 2 * b + 1
            # residual row: x at g_a, 1 at o_a, -y at g_b, -1 at o_b; A = sum of its outer products
            blk = {(ga, ga): sxx, (ga, oa): sx, (oa, oa): sw, (gb, gb): syy, (gb, ob): sy, (ob, ob): sw,
                   (ga, gb): -sxy, (ga, ob): -sx, (oa, gb): -sy, (oa, ob): -sw}
            for (i, j), v in blk.items():
                A[i, j] += v
                if i != j:
                    A[j, i] += v
        lam = 1e-6 * total
        A += lam * np.eye(2 * n)
        rhs = lam * np.tile([1.0, 0.0], n)
        free = np.arange(2, 2 * n)
        fixed = np.array([1.0, 0.0])
        if len(free):
            sol = np.linalg.solve(A[np.ix_(free, free)], rhs[free] - A[np.ix_(free, [0, 1])] @ fixed)
            theta = np.concatenate([fixed, sol])
        for (a, b), (x, y, _) in samples.items():
            r = theta[2 * a] * x + theta[2 * a + 1] - theta[2 * b] * y - theta[2 * b + 1]
            sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-6)
            ar = np.abs(r) / (cfg.huber * sigma)
            weights[(a, b)] = np.where(ar <= 1.0, 1.0, 1.0 / np.maximum(ar, 1e-12))
    gain, offset = theta[0::2].copy(), theta[1::2].copy()
    bad = ~np.isfinite(gain) | ~np.isfinite(offset) | (gain <= 0.2) | (gain >= 5.0)
    gain[bad], offset[bad] = 1.0, 0.0             # a degenerate fit: leave that submap's tone alone
    pairs = []
    for (a, b), (x, y, nf) in samples.items():
        d0 = y - x
        d1 = (gain[b] * y + offset[b]) - (gain[a] * x + offset[a])
        pairs.append({"a": a, "b": b, "frames": nf, "samples": int(len(x)),
                      "mean_gap_before": float(d0.mean()), "rms_gap_before": float(np.sqrt((d0 ** 2).mean())),
                      "mean_gap_after": float(d1.mean()), "rms_gap_after": float(np.sqrt((d1 ** 2).mean()))})
    return ToneFit(gain, offset, pairs)


def fold_terms(terms: np.ndarray | None, gain: float, offset: float) -> np.ndarray | None:
    """Per-frame grids [..., 2, gh, gw] (or a sensor field [3, fh, fw]: gain-1, offset, drift shape)
    for a map whose gray became ``gain * gray + offset``: the same frames out (module docstring)."""
    if terms is None:
        return None
    t = np.array(terms, np.float64)
    one_a = 1.0 + t[..., 0, :, :]
    out = t.copy()
    out[..., 0, :, :] = one_a / gain - 1.0
    out[..., 1, :, :] = t[..., 1, :, :] - one_a * offset / gain
    return out.astype(np.asarray(terms).dtype)


def apply_tone(gray: np.ndarray, gain: float, offset: float) -> np.ndarray:
    """``gain * gray + offset``, clipped to [0, 1] (the mapper's range of a Gaussian's gray)."""
    g = np.asarray(gray)
    return np.clip(gain * g.astype(np.float64) + offset, 0.0, 1.0).astype(g.dtype)


def recentre(terms: np.ndarray) -> tuple[float, float]:
    """(gain, offset) whose fold (:func:`fold_terms`) gives ``terms`` (grids [K, 2, gh, gw] or a
    field [3, fh, fw]) zero mean gain-1 and offset: the mean of 1 + a and the mean of b."""
    t = np.asarray(terms, np.float64)
    return float((1.0 + t[..., 0, :, :]).mean()), float(t[..., 1, :, :].mean())


def scaled_mask(mask: np.ndarray | None, cam: PinholeCamera) -> np.ndarray | None:
    """A static pixel mask (True = use) resized to ``cam``'s size (nearest)."""
    if mask is None:
        return None
    m = np.asarray(mask, np.uint8)
    if m.shape != (cam.height, cam.width):
        m = cv2.resize(m, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
    return m > 0


def align_submaps(parts: list[dict], poses: dict[int, np.ndarray], cam: PinholeCamera,
                  cfg: ToneConfig | None = None, backend: str = "auto", mask: np.ndarray | None = None
                  ) -> tuple[list[dict], ToneFit]:
    """Submaps in one tone (module docstring). ``parts[s]``: ``ply`` (PLY arrays), ``frames`` (the
    frames it mapped), ``appearance`` ([len(frames), 2, gh, gw] or None) and ``sensor_field``
    ([3, fh, fw] or None); ``poses`` maps a frame to its T_cw (frames without one are not used for
    the fit). Returns copies of the parts with ``ply["gray"]`` and the terms transformed (the field
    when there is one, else the per-frame grids), and the fit."""
    cfg = cfg or ToneConfig()
    n = len(parts)
    if not cfg.enabled or not cfg.align or n < 2:
        return [dict(p) for p in parts], ToneFit(np.ones(n), np.zeros(n))
    small = cam.scaled(cfg.scale) if cfg.scale != 1.0 else cam
    m = scaled_mask(mask, small)
    frames = [[int(f) for f in p["frames"] if int(f) in poses] for p in parts]

    def render(s: int, fs: list[int]):
        return render_gray(parts[s]["ply"], np.stack([poses[f] for f in fs]), small, backend)

    fit = fit_tones(shared_samples(frames, render, cfg, m), n, cfg)
    out = []
    for p, g, o in zip(parts, fit.gain, fit.offset):
        q = dict(p)
        q["ply"] = dict(p["ply"], gray=apply_tone(p["ply"]["gray"], g, o))
        if p.get("sensor_field") is not None:
            q["sensor_field"] = fold_terms(p["sensor_field"], g, o)
        else:
            q["appearance"] = fold_terms(p.get("appearance"), g, o)
        out.append(q)
    return out, fit


def bilinear_weights(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i0, i1, w1) [n_out]: output sample ``y`` of a bilinear resize from ``n_in`` cells is
    ``(1 - w1) v[i0] + w1 v[i1]`` (half-pixel centres, edge clamped: torch's ``align_corners=False``,
    as :func:`~tomgs_recon.mapping.appearance.appearance_fields`)."""
    src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, src - i0


def fit_terms(gray: np.ndarray, target: np.ndarray, init: np.ndarray, prior: float = 0.01,
              mask: np.ndarray | None = None) -> np.ndarray:
    """Grid [2, gh, gw] (gain-1, offset) minimising ``sum ((1 + a) gray + b - target)^2`` over the
    pixels (``mask`` True, all by default) plus ``prior`` x (pixels per cell) x the squared distance to
    ``init`` [2, gh, gw] (module docstring, Refit). ``gray``, ``target`` [H, W]."""
    h, w = gray.shape
    init = np.asarray(init, np.float64)
    gh, gw = init.shape[1:]
    y0, y1, wy = bilinear_weights(h, gh)
    x0, x1, wx = bilinear_weights(w, gw)
    keep = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    yy, xx = np.nonzero(keep)
    if len(yy) == 0:
        return init.copy()
    g = gray[yy, xx].astype(np.float64)
    n_cells = gh * gw
    rows, cols, vals = [], [], []
    for ci, cw in ((y0[yy], 1 - wy[yy]), (y1[yy], wy[yy])):
        for cj, ww in ((x0[xx], 1 - wx[xx]), (x1[xx], wx[xx])):
            cell = ci * gw + cj
            rows += [np.arange(len(yy))] * 2
            cols += [cell, n_cells + cell]
            vals += [cw * ww * g, cw * ww]
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(len(yy), 2 * n_cells))
    theta0 = init.reshape(-1)
    r0 = g + J @ theta0 - target[yy, xx].astype(np.float64)
    lam = prior * len(yy) / n_cells
    A = (J.T @ J).toarray() + lam * np.eye(2 * n_cells)
    delta = np.linalg.solve(A, -(J.T @ r0))
    return (theta0 + delta).reshape(2, gh, gw)
