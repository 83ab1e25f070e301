"""Two-view initialisation of a segment's second keyframe from the essential matrix.

Dense BA started from "no motion, constant depth" can settle in a rotation/translation
ambiguity when the first baseline is short: a small yaw and a small sideways step move the image
alike until the depth variation separates them. In a corridor (simulated, aggressive motion) the
warm-up converged with 40-60 degree errors in the translation direction *with exact flow
targets*, and the rest of the sequence inherited them (ATE 14 % of the path). The classic remedy
(ORB-SLAM, COLMAP's two-view start) is a RANSAC essential matrix on the correspondences; here
they are the motion filter's dense flow from the anchor keyframe, sampled on the 1/8 grid.

:func:`essential_pose` returns the relative pose only when the two views carry real parallax
(median rotation-compensated parallax angle of the inliers above ``min_parallax_deg``) and RANSAC keeps
enough inliers; pure rotation and tiny baselines fall back to the caller's motion model. The
anchor's and the new keyframe's disparities start from the triangulated inliers: started from the
constant initial disparity, the first BA step moved the correct pose back into the ambiguity.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class TwoViewConfig:
    """Essential-matrix initialisation (project values)."""

    enabled: bool = True
    """essential-matrix start of each segment's second keyframe"""
    min_weight: float = 0.1
    """grid cells with a lower confidence are not used"""
    min_points: int = 40
    """fewer usable cells: no estimate"""
    ransac_px: float = 0.25
    """RANSAC inlier threshold in grid px (2 px at full resolution)"""
    min_inliers: float = 0.5
    """inlier fraction below this: no estimate"""
    min_parallax_deg: float = 0.5
    """median rotation-compensated parallax angle of the inliers (ORB-SLAM's initialiser asks for ~1 degree
    on sparse features)"""


def essential_pose(target: np.ndarray, weight: np.ndarray, intr: tuple[float, float, float, float],
                   median_depth: float, cfg: TwoViewConfig = TwoViewConfig(),
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
    """``(T_21, disp_1, disp_2, info)`` from grid flow: the relative pose (4x4, view-1 to view-2
    camera coordinates) and both views' grid disparities from the triangulated inliers (cells
    without a point get the median; view 2's by projecting view 1's points, nearest cell, the
    nearest point winning).

    ``target`` (h, w, 2): where the grid cells of view 1 land in view 2 (grid px); ``weight``
    (h, w): their confidences; ``intr``: grid (fx, fy, cx, cy). The unit-norm translation is
    scaled so that the inliers' median triangulated depth equals ``median_depth`` (keeps the
    segment's gauge). Returns None when the estimate is not trustworthy (see module docstring).
    """
    h, w = weight.shape
    fx, fy, cx, cy = intr
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    use = (weight > cfg.min_weight) & np.isfinite(target).all(-1)
    if int(use.sum()) < cfg.min_points:
        return None
    p1 = np.stack([(xs[use] - cx) / fx, (ys[use] - cy) / fy], -1)
    t = target[use].astype(np.float64)
    p2 = np.stack([(t[:, 0] - cx) / fx, (t[:, 1] - cy) / fy], -1)
    thr = cfg.ransac_px / max(fx, fy)
    cv2.setRNGSeed(seed)
    try:
        # USAC_ACCURATE: RANSAC with local optimisation on the inliers. Plain RANSAC returns a
        # minimal 5-point model: at ~0.6 grid px of parallax, exact flow gave a 0.28 degree
        # rotation error (USAC_ACCURATE: 5e-5 degrees)
        E, inl = cv2.findEssentialMat(p1, p2, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999, threshold=thr)
    except cv2.error:       # degenerate input (e.g. pure rotation): no essential matrix
        return None
    if E is None or E.shape[0] < 3 or inl is None:
        return None
    E = np.ascontiguousarray(E[:3])
    inl = inl.ravel() > 0
    if inl.mean() < cfg.min_inliers:
        return None
    n, R, tvec, mask, X = cv2.recoverPose(E, p1, p2, np.eye(3), distanceThresh=1e4, mask=inl.astype(np.uint8).copy())
    good = mask.ravel() > 0
    if good.sum() < cfg.min_points:
        return None
    # parallax: angle left after removing the rotation (pure rotation -> ~0: t is meaningless)
    r1 = np.c_[p1[good], np.ones(int(good.sum()))] @ R.T
    r2 = np.c_[p2[good], np.ones(int(good.sum()))]
    cosang = (r1 * r2).sum(1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1))
    parallax = float(np.degrees(np.median(np.arccos(np.clip(cosang, -1.0, 1.0)))))
    if parallax < cfg.min_parallax_deg:
        return None
    Xh = X[:, good]
    z = Xh[2] / Xh[3]
    z = z[np.isfinite(z) & (z > 0)]
    if z.size < cfg.min_points:
        return None
    s = median_depth / float(np.median(z))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tvec.ravel() * s
    # triangulated points of view 1 (scaled), their grid cells, and their depth in view 2
    z1 = Xh[2] / Xh[3] * s
    ok = np.isfinite(z1) & (z1 > 0)
    cells = np.flatnonzero(use)[good][ok]
    P1 = np.c_[p1[good][ok] * z1[ok, None], z1[ok]]
    disp1 = np.full(h * w, 1.0 / median_depth)
    disp1[cells] = 1.0 / z1[ok]
    P2 = P1 @ R.T + T[:3, 3]
    front = P2[:, 2] > 1e-6
    u = np.rint(fx * P2[front, 0] / P2[front, 2] + cx).astype(np.int64)
    v = np.rint(fy * P2[front, 1] / P2[front, 2] + cy).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    zbuf = np.full(h * w, np.inf)
    np.minimum.at(zbuf, v[inside] * w + u[inside], P2[front, 2][inside])
    disp2 = np.where(np.isfinite(zbuf), 1.0 / zbuf, 1.0 / median_depth)
    info = {"inliers": float(inl.mean()), "parallax_deg": parallax, "points": int(good.sum())}
    return T, disp1.reshape(h, w), disp2.reshape(h, w), info
