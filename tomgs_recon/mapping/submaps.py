"""Submaps: overlapping chunks of the mapping keyframes, each Gaussian's owner, and the merge.

A long trajectory is mapped as ``n`` independent submaps from the fixed poses and merged into one
map. Three pure steps:

* **Split** (:func:`split_keyframes`). Each keyframe has an *anchor*, the point it looks at: its
  camera centre plus its median depth along the optical axis, so a camera that pans on the spot
  still moves along the anchor path. The keyframes (in time order) are cut into ``n`` contiguous
  runs of equal *progress*, halfway between equal anchor-path length and equal keyframe count (a
  submap neither spans a long fast stretch with few keyframes nor piles up keyframes standing
  still). Each run is *owned* by one submap. A submap's views are its owned keyframes plus an
  overlap margin: the ``overlap`` neighbouring keyframes on each side along the trajectory, and
  every other keyframe (a revisit) of which at least ``covis_min`` of the depth samples lie in view
  of an owned keyframe, so both passes over a revisited place map it from all its views.
* **Ownership** (:func:`point_owner`). A Gaussian centre belongs to the submap owning the keyframe
  that sees it from closest (in front of the camera, inside the image, no farther than
  ``depth_ratio`` times that keyframe's median depth): the view that resolves it finest, and a
  keyframe its owner trained on. A centre no keyframe sees goes to the keyframe with the nearest
  anchor. The owner is a function of the position alone, so applied to every submap's Gaussians it
  keeps each surface from exactly one submap: overlap regions are not doubled.
* **Merge** (:func:`merge_arrays`): the kept Gaussians of every submap, concatenated.

:func:`submap_count` turns ``auto`` into a count (rule in :class:`SubmapConfig`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class SubmapConfig:
    """``tomgs map --submaps``: how the keyframes are split (see module docstring)."""

    count: str = "1"
    """1 = one map (no submaps), N submaps, or auto (the rule below)"""
    max_keyframes: int = 60
    """auto: ceil(mapping keyframes / 60) submaps (each a mapping of its own: time and Gaussians per
    submap stay bounded; its views are read on demand, mapping/views.py)"""
    min_keyframes: int = 2
    """fewest owned keyframes per submap: N is capped at keyframes // 2"""
    overlap: int = 3
    """margin: neighbouring keyframes joined on each side along the trajectory"""
    covis_min: float = 0.3
    """margin: another keyframe (a revisit) joins when this fraction of its depth samples lies in view of
    one of the submap's owned keyframes"""
    depth_ratio: float = 2.0
    """'in view': in front, inside the image, at most this x the viewing keyframe's median depth (farther
    surfaces are resolved too coarsely to count)"""
    sample_step: int = 16
    """depth samples for covisibility: one per 16 x 16 px cell"""

    def check(self) -> None:
        """Raise ``ValueError`` naming the first option (as its flag) with an invalid value."""
        if self.count != "auto":
            try:
                ok = int(self.count) >= 1
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"--submaps {self.count!r}: must be auto or an integer >= 1")
        if not isinstance(self.max_keyframes, int) or self.max_keyframes < 1:
            raise ValueError(f"--submap-keyframes {self.max_keyframes}: must be >= 1")
        if not isinstance(self.overlap, int) or self.overlap < 0:
            raise ValueError(f"--submap-overlap {self.overlap}: must be >= 0")
        if not 0.0 < self.covis_min <= 1.0:
            raise ValueError(f"--submap-covis {self.covis_min}: must be in (0, 1]")
        for name in ("min_keyframes", "sample_step"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"submaps.{name} {getattr(self, name)}: must be >= 1")
        if not self.depth_ratio > 0:
            raise ValueError(f"submaps.depth_ratio {self.depth_ratio}: must be > 0")


@dataclass
class Submap:
    """One chunk: indices into the K mapping keyframes (time order)."""

    index: int
    owned: np.ndarray
    """int [n_owned] keyframes this submap owns (contiguous along the trajectory)"""
    views: np.ndarray
    """int [n_views] sorted: owned + the overlap margin"""


def submap_count(spec: str, n_keyframes: int, cfg: SubmapConfig) -> int:
    """The number of submaps for ``spec`` (``"auto"`` or an integer) and ``n_keyframes``:
    auto is ceil(n / max_keyframes); either is capped so every submap owns >= min_keyframes."""
    n = math.ceil(n_keyframes / cfg.max_keyframes) if spec == "auto" else int(spec)
    return max(1, min(n, n_keyframes // cfg.min_keyframes))


def camera_centres(T_cw: np.ndarray) -> np.ndarray:
    """[K,3] camera centres of world-to-camera poses [K,4,4]."""
    T_cw = np.asarray(T_cw, np.float64)
    return -np.einsum("kji,kj->ki", T_cw[:, :3, :3], T_cw[:, :3, 3])


def keyframe_anchors(T_cw: np.ndarray, median_depth: np.ndarray) -> np.ndarray:
    """[K,3] the point each keyframe looks at: centre + median depth x optical axis (world)."""
    axis = np.asarray(T_cw, np.float64)[:, 2, :3]          # third row of R_cw = camera z in world
    return camera_centres(T_cw) + np.asarray(median_depth, np.float64)[:, None] * axis


def sample_points(depth: np.ndarray, valid: np.ndarray, T_cw: np.ndarray, K: np.ndarray,
                  step: int = 16) -> np.ndarray:
    """[M,3] world points of one keyframe's depth, one valid pixel per ``step`` x ``step`` cell."""
    h, w = depth.shape
    v, u = np.mgrid[step // 2:h:step, step // 2:w:step]
    z = depth[v, u]
    ok = valid[v, u] & (z > 0) & np.isfinite(z)
    u, v, z = u[ok].astype(np.float64), v[ok].astype(np.float64), z[ok].astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    return (pc - t) @ R          # R^T (p_c - t)


def in_view(points: np.ndarray, T_cw: np.ndarray, K: np.ndarray, width: int, height: int,
            max_depth: np.ndarray) -> np.ndarray:
    """bool [M, V]: point m is in front of view v, projects inside its image and lies no farther
    than ``max_depth[v]`` (``T_cw`` [V,4,4])."""
    p = np.einsum("vij,mj->mvi", T_cw[:, :3, :3], points) + T_cw[:, :3, 3][None]
    z = p[..., 2]
    zs = np.where(z > 1e-9, z, 1.0)
    u = K[0, 0] * p[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p[..., 1] / zs + K[1, 2]
    return (z > 1e-9) & (z <= np.asarray(max_depth)[None]) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def _progress(anchors: np.ndarray) -> np.ndarray:
    """[K] in [0, 1], strictly increasing: mean of anchor-path length and keyframe count fractions."""
    k = len(anchors)
    if k == 1:
        return np.zeros(1)
    step = np.linalg.norm(np.diff(anchors, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    by_count = np.arange(k) / (k - 1)
    return 0.5 * (arc / arc[-1] + by_count) if arc[-1] > 0 else by_count


def split_keyframes(T_cw: np.ndarray, median_depth: np.ndarray, n: int, overlap: int = 3,
                    points: list[np.ndarray] | None = None, K: np.ndarray | None = None,
                    size: tuple[int, int] | None = None, covis_min: float = 0.3,
                    depth_ratio: float = 2.0) -> list[Submap]:
    """Split K keyframes (poses ``T_cw`` [K,4,4] in time order, ``median_depth`` [K]) into ``n``
    overlapping submaps (module docstring). With ``points`` (each keyframe's world depth samples,
    :func:`sample_points`), intrinsics ``K`` and ``size`` (width, height), covisible keyframes
    elsewhere on the trajectory join the margin too. Runs that come out empty (a jump in the
    trajectory wider than a run) are left out, so fewer than ``n`` submaps can come back."""
    T_cw = np.asarray(T_cw, np.float64)
    k = len(T_cw)
    if k == 0:
        return []
    n = max(1, min(int(n), k))
    run = np.minimum((_progress(keyframe_anchors(T_cw, median_depth)) * n).astype(int), n - 1)
    owned = [np.flatnonzero(run == i) for i in range(n)]
    owned = [o for o in owned if len(o)]
    seen = None
    if points is not None and len(owned) > 1:
        if K is None or size is None:
            raise ValueError("split_keyframes: covisibility needs the intrinsics K and the image size")
        max_d = depth_ratio * np.asarray(median_depth, np.float64)
        # seen[j, i]: fraction of keyframe j's samples in view of keyframe i
        seen = np.zeros((k, k))
        for j, pts in enumerate(points):
            if len(pts):
                seen[j] = in_view(np.asarray(pts, np.float64), T_cw, K, size[0], size[1], max_d).mean(axis=0)
    out = []
    for i, own in enumerate(owned):
        views = set(range(max(own[0] - overlap, 0), min(own[-1] + overlap + 1, k)))
        if seen is not None:
            views.update(int(j) for j in np.flatnonzero(seen[:, own].max(axis=1) >= covis_min))
        out.append(Submap(i, own, np.array(sorted(views), int)))
    return out


def keyframe_owner(submaps: list[Submap], k: int) -> np.ndarray:
    """int [k]: the submap owning each of the ``k`` keyframes (-1 = none)."""
    owner = np.full(k, -1, int)
    for s in submaps:
        owner[s.owned] = s.index
    return owner


def point_owner(points: np.ndarray, T_cw: np.ndarray, median_depth: np.ndarray, K: np.ndarray,
                size: tuple[int, int], kf_owner: np.ndarray, depth_ratio: float = 2.0,
                chunk: int = 4096) -> np.ndarray:
    """int [G]: the submap owning each point (a Gaussian centre; module docstring). ``T_cw`` [K,4,4]
    and ``median_depth`` [K] of the keyframes, ``kf_owner`` [K] from :func:`keyframe_owner`."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    T_cw = np.asarray(T_cw, np.float64)
    centres = camera_centres(T_cw)
    anchors = keyframe_anchors(T_cw, median_depth)
    max_d = depth_ratio * np.asarray(median_depth, np.float64)
    out = np.empty(len(points), int)
    for a in range(0, len(points), chunk):
        x = points[a:a + chunk]
        vis = in_view(x, T_cw, K, size[0], size[1], max_d)
        dist = np.linalg.norm(x[:, None] - centres[None], axis=2)
        best = np.where(vis, dist, np.inf).argmin(axis=1)
        none = ~vis.any(axis=1)
        if none.any():
            best[none] = np.linalg.norm(x[none][:, None] - anchors[None], axis=2).argmin(axis=1)
        out[a:a + chunk] = np.asarray(kf_owner)[best]
    return out


def merge_arrays(parts: list[dict[str, np.ndarray]], keep: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Concatenate, name by name, the rows ``keep[i]`` (bool) of each part (dicts with the same
    names, arrays with one row per Gaussian)."""
    if not parts:
        raise ValueError("merge_arrays: no parts")
    names = list(parts[0])
    for p, m in zip(parts, keep):
        if set(p) != set(names):
            raise ValueError(f"merge_arrays: parts have different arrays ({sorted(p)} vs {sorted(names)})")
        if any(len(p[nm]) != len(m) for nm in names):
            raise ValueError("merge_arrays: a keep mask does not match its part's length")
    return {nm: np.concatenate([np.asarray(p[nm])[np.asarray(m, bool)] for p, m in zip(parts, keep)])
            for nm in names}
