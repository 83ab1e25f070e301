"""Trajectory alignment: Umeyama's closed-form similarity / rigid fit and timestamp association."""
from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares (s, R, t) with dst ≈ s·R·src + t (Umeyama 1991, eqs. 40–42).

    ``src`` and ``dst`` are (N, 3) corresponding points, N >= 3. With ``with_scale=False`` the
    rigid (SE(3)) fit is returned with s = 1.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N,3) arrays of equal shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"umeyama needs at least 3 correspondences, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / n
    cov = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def associate(t_est: np.ndarray, t_ref: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_ref) matching each estimate to the nearest reference stamp within
    ``max_diff`` seconds, one-to-one, in time order (evo's default tolerance is 0.01 s)."""
    t_est = np.asarray(t_est, dtype=np.float64)
    t_ref = np.asarray(t_ref, dtype=np.float64)
    order = np.argsort(t_ref)
    tr = t_ref[order]
    pos = np.clip(np.searchsorted(tr, t_est), 1, max(len(tr) - 1, 1))
    left = tr[pos - 1]
    right = tr[np.minimum(pos, len(tr) - 1)]
    choose_right = np.abs(right - t_est) < np.abs(t_est - left)
    best = np.where(choose_right, pos, pos - 1)
    best = np.clip(best, 0, len(tr) - 1)
    ok = np.abs(tr[best] - t_est) <= max_diff
    i_est = np.nonzero(ok)[0]
    i_ref = order[best[ok]]
    # enforce one-to-one: keep the first estimate for each reference index
    _, first = np.unique(i_ref, return_index=True)
    keep = np.sort(first)
    return i_est[keep], i_ref[keep]
