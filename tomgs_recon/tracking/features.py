"""Sparse features for the tracker's hard cases: pose seeds when dense flow loses its confidence,
and relocalisation of a new segment against earlier keyframes.

Dense flow from a constant-velocity guess collapses when the image moves by a large fraction of
its width between keyframes (fast pans, dropped frames, a covered lens): its confidence falls
below the divergence test's floor and the frontend restarts. Descriptor matches do not depend on
the guess. They are found on the tracker's own images (OpenCV ORB by default, SIFT as an
option; OpenCV 5 moved AKAZE to the contrib modules) and verified by RANSAC, so an object moving on its own path (a passing car) falls
out as outliers instead of pulling the estimate.

* :func:`relative_pose` -- the pose of a new frame relative to a keyframe, rotation first: the
  essential matrix (RANSAC with local optimisation) gives the rotation and the direction of
  travel; when the views have no parallax (a pure pan) the rotation comes from the homography
  instead. The keyframe's depths at the inliers then fix the translation's length by
  Levenberg-Marquardt PnP on the inliers (no depth: the caller's speed).
* :func:`locate` -- PnP RANSAC of a frame's features against the 3-D points of another keyframe
  (its features lifted with its depths), the pose in that keyframe's world and gauge.
* :func:`sim3_between` -- the similarity taking a segment's world to an earlier segment's world
  from the same matches lifted in both (Umeyama), checked against the PnP pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tomgs_recon.geometry.align import umeyama


@dataclass
class FeatureConfig:
    """Sparse-feature parameters (project values)."""

    enabled: bool = True
    """sparse-feature pose seeds and relocalisation on"""
    detector: str = "orb"
    """orb | sift (OpenCV); orb: ~4 ms per 160x128 frame"""
    n_features: int = 1000
    """ORB/SIFT keypoints per frame"""
    min_side: int = 128
    """px: smaller images are upsampled to this shorter side before detection (ORB's 31-px patch and border
    leave no room in an 80x60 frame); keypoints are mapped back to the working size"""
    ratio: float = 0.9
    """ratio test on the two nearest descriptors (0.8: 20 matches across 0.4 m and 10 degrees at 160x128,
    0.9: 80; RANSAC removes the rest)"""
    count_ratio: float = 0.8
    """the stricter test when matches are only counted (no RANSAC after it): at 0.9 a covered lens's noise
    matched as often as the scene"""
    ransac_px: float = 2.0
    """RANSAC inlier threshold, pixels at the working resolution"""
    min_inliers: int = 25
    """fewer verified matches: no estimate"""
    min_inlier_ratio: float = 0.35
    """inliers / matches below this: no estimate"""
    min_parallax_deg: float = 0.5
    """below: pure rotation, the homography gives the rotation"""
    max_point_gap: float = 0.1
    """relocalisation: median distance of the segment's points mapped by the similarity from the earlier
    ones, relative to depth"""
    link_min_inliers: int = 15
    """relocalisation PnP: fewer inliers, no link (160x128, 10 degrees and 0.4 m apart: 15-20 of ~80 matches
    are right, GT depth)"""
    link_min_inlier_ratio: float = 0.15
    """relocalisation PnP: fewer inliers per match than this, no link"""


def grid_to_pixel_intrinsics(intr) -> np.ndarray:
    """Full-resolution K of the 1/8-grid intrinsics (inverse of the resizing rule c' = (c + 0.5) s - 0.5)."""
    fx, fy, cx, cy = (float(v) for v in intr)
    return np.array([[8 * fx, 0, (cx + 0.5) * 8 - 0.5], [0, 8 * fy, (cy + 0.5) * 8 - 0.5], [0, 0, 1.0]])


class Features:
    """Keypoints (M, 2) float32 pixels and descriptors of one image."""

    def __init__(self, pts: np.ndarray, desc: np.ndarray | None, norm: int):
        self.pts, self.desc, self.norm = pts, desc, norm

    def __len__(self) -> int:
        return 0 if self.desc is None else len(self.pts)


def detect(image: np.ndarray, cfg: FeatureConfig, mask: np.ndarray | None = None) -> Features:
    """Keypoints and descriptors of an 8-bit image (static-mask pixels excluded)."""
    if cfg.detector == "orb":
        det, norm = cv2.ORB.create(nfeatures=cfg.n_features, fastThreshold=10), cv2.NORM_HAMMING
    elif cfg.detector == "sift":
        det, norm = cv2.SIFT.create(nfeatures=cfg.n_features), cv2.NORM_L2
    else:
        raise ValueError(f"unknown feature detector {cfg.detector!r} (orb or sift)")
    img = np.ascontiguousarray(image, np.uint8)
    m = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
    h, w = img.shape[:2]
    s = cfg.min_side / min(h, w) if cfg.min_side > 0 else 1.0
    if s > 1.0:
        size = (round(w * s), round(h * s))
        img = cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)
        m = None if m is None else cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
    kps, desc = det.detectAndCompute(img, m)
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    if s > 1.0:   # pixel centres at integers on both grids: x = (x_up + 0.5) w / w_up - 0.5
        pts = (pts + 0.5) * np.array([w / img.shape[1], h / img.shape[0]], np.float32) - 0.5
    return Features(pts, desc, norm)


def match(a: Features, b: Features, cfg: FeatureConfig, ratio: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of ratio-test matches from ``a`` to ``b``, one per point of ``b``
    (``ratio`` overrides ``cfg.ratio``)."""
    ratio = cfg.ratio if ratio is None else ratio
    if len(a) < 2 or len(b) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    knn = cv2.BFMatcher(a.norm).knnMatch(a.desc, b.desc, k=2)
    best: dict[int, tuple[float, int]] = {}
    for m in knn:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            if m[0].trainIdx not in best or m[0].distance < best[m[0].trainIdx][0]:
                best[m[0].trainIdx] = (m[0].distance, m[0].queryIdx)
    ib = np.array(sorted(best), np.int64)
    ia = np.array([best[i][1] for i in ib.tolist()], np.int64)
    return ia, ib


def count_consistent(pa: np.ndarray, pb: np.ndarray, K: np.ndarray, cfg: FeatureConfig, few: int = 30) -> int:
    """Number of matches: all of them when there are ``few`` or more, else those an essential
    matrix (RANSAC, ``ransac_px``) explains -- a handful of chance matches (a covered lens) fit
    a 5-point model only partly, a few real ones (most of the view hidden) fit it all."""
    n = len(pa)
    if n >= few or n < 5:
        return int(n)
    try:
        E, inl = cv2.findEssentialMat(pa.astype(np.float64), pb.astype(np.float64), K, method=cv2.RANSAC,
                                      prob=0.999, threshold=0.5 * cfg.ransac_px)
    except cv2.error:
        return 0
    return 0 if E is None or inl is None else int(inl.sum())


def count_along_flow(pa: np.ndarray, pb: np.ndarray, target: np.ndarray, weight: np.ndarray,
                     radius_px: float, min_weight: float = 0.05) -> int:
    """Number of matches (``pa`` in view a -> ``pb`` in view b, pixels) that a dense flow from a to
    b confirms: ``pb`` within ``radius_px`` of where the flow takes ``pa``, at a flow cell whose
    confidence is above ``min_weight``. ``target`` (h, w, 2): 1/8-grid coordinates in b of a's
    grid cells, ``weight`` (h, w) their confidence (the motion filter's pooled flow).

    Two independent measurements agreeing is the evidence a low match count lacks: descriptor
    matches found without any motion guess land where the flow says only when both saw the same
    scene. A chance match falls inside the radius with probability about pi r^2 / image area
    (~0.1-0.5 % at r = 6 px on 160x128-320x256), so a covered lens's chance matches (50-130 per
    candidate at ratio 0.9) give 0-3, while a textured wall a metre away that yields as few
    matches by count (7-35) gives 20-50 for a keyframe step of 3-4 degrees (bench/RESULTS.md,
    "Keyframe verification along the dense flow")."""
    if len(pa) == 0:
        return 0
    tgt = np.asarray(target, np.float64)
    w = np.asarray(weight, np.float64)
    w = w[..., 0] if w.ndim == 3 else w
    a = np.asarray(pa, np.float64)
    px = (sample_grid(tgt[..., 0], a) + 0.5) * 8.0 - 0.5      # grid coordinate -> pixel (resizing rule)
    py = (sample_grid(tgt[..., 1], a) + 0.5) * 8.0 - 0.5
    b = np.asarray(pb, np.float64)
    near = np.hypot(px - b[:, 0], py - b[:, 1]) < radius_px
    return int((near & (sample_grid(w, a) > min_weight)).sum())


def sample_grid(grid: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear sample of a 1/8-grid map (h, w) at pixel positions (M, 2) (pixel-centre rule)."""
    h, w = grid.shape
    x = np.clip((pts[:, 0] + 0.5) / 8.0 - 0.5, 0, w - 1)
    y = np.clip((pts[:, 1] + 0.5) / 8.0 - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    g = np.asarray(grid, np.float64)
    return ((1 - fy) * ((1 - fx) * g[y0, x0] + fx * g[y0, x1]) + fy * ((1 - fx) * g[y1, x0] + fx * g[y1, x1]))


def lift(pts: np.ndarray, disp_grid: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame 3-D points (M, 3) of pixels with their grid disparity; and which are valid."""
    d = sample_grid(disp_grid, pts)
    ok = np.isfinite(d) & (d > 1e-6)
    z = np.where(ok, 1.0 / np.maximum(d, 1e-6), 0.0)
    X = np.c_[(pts[:, 0] - K[0, 2]) / K[0, 0] * z, (pts[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    return X, ok


def _to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).ravel()
    return T


def _rotation_from_homography(H: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float]:
    """Nearest rotation to K^-1 H K and how far from a rotation it is (singular value spread)."""
    Hn = np.linalg.inv(K) @ H @ K
    U, S, Vt = np.linalg.svd(Hn)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, float(S[0] / max(S[2], 1e-12))


def relative_pose(fa: Features, fb: Features, disp_a: np.ndarray | None, K: np.ndarray,
                  cfg: FeatureConfig, speed: float = 0.0, seed: int = 0) -> tuple[np.ndarray, dict] | None:
    """``(T_ba, info)``: pose of view b relative to view a (a-camera to b-camera coordinates) from
    feature matches, rotation first (module docstring); ``disp_a`` the 1/8-grid disparity of a
    (its gauge sets the translation's length), ``speed`` the length to use without depths.
    None when RANSAC keeps too few matches."""
    ia, ib = match(fa, fb, cfg)
    if len(ia) < cfg.min_inliers:
        return None
    pa, pb = fa.pts[ia].astype(np.float64), fb.pts[ib].astype(np.float64)
    cv2.setRNGSeed(seed)
    f = float(K[0, 0])
    try:
        E, inl = cv2.findEssentialMat(pa, pb, K, method=cv2.USAC_ACCURATE, prob=0.999, threshold=cfg.ransac_px)
    except cv2.error:
        E, inl = None, None
    H, inl_h = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, cfg.ransac_px)
    n_e = 0 if inl is None or E is None or E.shape[0] < 3 else int(inl.sum())
    n_h = 0 if inl_h is None or H is None else int(inl_h.sum())
    info = {"matches": int(len(ia)), "inliers_e": n_e, "inliers_h": n_h}
    R, tdir, use, parallax = None, np.zeros(3), None, 0.0
    if n_e >= cfg.min_inliers:
        _, R_e, t_e, mask = cv2.recoverPose(np.ascontiguousarray(E[:3]), pa, pb, K, mask=inl.copy())
        good = mask.ravel() > 0
        if good.sum() >= cfg.min_inliers:
            ra = np.c_[pa[good], np.ones(good.sum())] @ np.linalg.inv(K).T @ R_e.T
            rb = np.c_[pb[good], np.ones(good.sum())] @ np.linalg.inv(K).T
            c = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
            parallax = float(np.degrees(np.median(np.arccos(np.clip(c, -1, 1)))))
            R, tdir, use = R_e, t_e.ravel(), good
    info["parallax_deg"] = round(parallax, 3)
    if R is None or parallax < cfg.min_parallax_deg:
        # a pan without parallax: the essential matrix's translation is noise, its rotation unstable
        if n_h < cfg.min_inliers:
            return None
        R_h, spread = _rotation_from_homography(H, K)
        if spread <= 1.1:                   # K^-1 H K is a rotation: a pan
            R, tdir, use = R_h, np.zeros(3), inl_h.ravel() > 0
            info["model"] = "rotation"
        elif R is None:                     # a plane seen with translation, not a rotation
            return None
        else:                               # little parallax, but not a rotation either
            info["model"] = "essential"
    else:
        info["model"] = "essential"
    n_in = int(use.sum())
    if n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * len(ia):
        return None
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tdir * speed
    if disp_a is not None:
        X, ok = lift(pa, disp_a, K)
        sel = use & ok
        if sel.sum() >= cfg.min_inliers:
            rvec = cv2.Rodrigues(R)[0]
            rv, tv = cv2.solvePnPRefineLM(X[sel], pb[sel], K, None, rvec.copy(), T[:3, 3].reshape(3, 1).copy())
            Tp = _to_T(rv, tv)
            Xb = X[sel] @ Tp[:3, :3].T + Tp[:3, 3]
            err = np.linalg.norm(Xb[:, :2] / np.maximum(Xb[:, 2:], 1e-9) * f + K[:2, 2] - pb[sel], axis=1)
            # the refined pose must still explain the inliers (depths of a fresh segment are rough)
            if np.isfinite(Tp).all() and np.median(err) < 2 * cfg.ransac_px and (Xb[:, 2] > 0).mean() > 0.9:
                T = Tp
                info["pnp_median_px"] = round(float(np.median(err)), 3)
    info["inliers"] = n_in
    return T, info


def locate(fa: Features, X_a: np.ndarray, ok_a: np.ndarray, fb: Features, K: np.ndarray,
           cfg: FeatureConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """PnP RANSAC of ``fb``'s keypoints against ``fa``'s lifted points ``X_a`` (M_a, 3) (any frame:
    the pose is in that frame). Returns ``(T_b_from_Xframe, ia, ib, inliers)`` with the matched
    index pairs and the inlier mask over them, or None."""
    ia, ib = match(fa, fb, cfg)
    keep = ok_a[ia]
    ia, ib = ia[keep], ib[keep]
    if len(ia) < cfg.link_min_inliers:
        return None
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_a[ia].astype(np.float64), fb.pts[ib].astype(np.float64), K, None,
                                             iterationsCount=300, reprojectionError=cfg.ransac_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None:
        return None
    mask = np.zeros(len(ia), bool)
    mask[inl.ravel()] = True
    if mask.sum() < cfg.link_min_inliers or mask.sum() < cfg.link_min_inlier_ratio * len(ia):
        return None
    rvec, tvec = cv2.solvePnPRefineLM(X_a[ia][mask].astype(np.float64), fb.pts[ib][mask].astype(np.float64),
                                      K, None, rvec, tvec)
    return _to_T(rvec, tvec), ia, ib, mask


def sim3_between(X_old_w: np.ndarray, X_new_w: np.ndarray, T_new_cw_old: np.ndarray,
                 T_new_cw_seg: np.ndarray, cfg: FeatureConfig) -> tuple[float, np.ndarray, np.ndarray] | None:
    """``(s, R, t)`` with X_old ≈ s R X_seg + t taking the new segment's world to the earlier one's.

    ``X_old_w`` / ``X_new_w``: the PnP inliers lifted in the earlier segment's world and in the
    new segment's; ``T_new_cw_old`` the linking keyframe's PnP pose (earlier world),
    ``T_new_cw_seg`` its pose in its own segment. The similarity is the one that maps the
    keyframe's segment pose onto its PnP pose, its scale the median depth ratio of the two
    liftings in that camera (robust to the rough depths of a young segment). Umeyama's scale of
    the two point sets must agree with it within 25 % and the mapped points must lie on the
    earlier ones (``max_point_gap``); Umeyama's rotation is not compared: from the points of one
    view it is poorly conditioned (15-22 degrees off on correct links at 160x128)."""
    if len(X_old_w) < cfg.link_min_inliers:
        return None
    zo = (X_old_w @ T_new_cw_old[:3, :3].T + T_new_cw_old[:3, 3])[:, 2]
    zn = (X_new_w @ T_new_cw_seg[:3, :3].T + T_new_cw_seg[:3, 3])[:, 2]
    ok = (zo > 0) & (zn > 0)
    if ok.sum() < cfg.link_min_inliers:
        return None
    lr = np.log(zo[ok] / zn[ok])
    med = float(np.median(lr))
    keep = np.flatnonzero(ok)[np.abs(lr - med) < 0.25]
    if len(keep) < cfg.link_min_inliers:
        return None
    s = float(np.exp(med))
    R_ao, t_ao = T_new_cw_old[:3, :3], T_new_cw_old[:3, 3]
    R_as, t_as = T_new_cw_seg[:3, :3], T_new_cw_seg[:3, 3]
    R = R_ao.T @ R_as
    t = R_ao.T @ (s * t_as - t_ao)
    s_u, _, _ = umeyama(X_new_w[keep], X_old_w[keep], with_scale=True)
    if abs(np.log(max(s_u, 1e-12) / s)) > 0.25:
        return None
    # the two liftings must describe one surface: mapped points within max_point_gap of depth
    gap = np.linalg.norm(s * X_new_w[keep] @ R.T + t - X_old_w[keep], axis=1) / np.maximum(zo[keep], 1e-9)
    if float(np.median(gap)) > cfg.max_point_gap:
        return None
    return s, R, t


def apply_sim3(T_cw: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera poses (N, 4, 4) of a segment moved by X' = s R X + t (camera units scaled by s)."""
    out = np.array(T_cw, np.float64, copy=True)
    Rk = out[:, :3, :3] @ R.T
    out[:, :3, 3] = s * out[:, :3, 3] - np.einsum("nij,j->ni", Rk, t)
    out[:, :3, :3] = Rk
    return out
