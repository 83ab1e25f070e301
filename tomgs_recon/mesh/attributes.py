"""Per-vertex values of a mesh sampled from rendered views (the radiometric map's value, so a
mesh can carry counts and kelvin at float precision rather than the TSDF's 8-bit colour).

A vertex takes the mean of the views that see it: projected with the OpenCV pixel-centre
convention (docs/ARCHITECTURE.md, conventions), sampled bilinearly, and counted only where the
rendered depth at that pixel agrees with the vertex depth (occlusion test) and the map is opaque.
Vertices no view sees take the value of the nearest vertex that is seen.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class VertexSampling:
    depth_rel_tol: float = 0.03
    """|z_vertex - z_rendered| <= this x z_rendered counts as visible"""
    min_alpha: float = 0.7
    """rendered opacity needed at the sample (as the TSDF's depth mask)"""


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` at float pixel coordinates (u right, v down; pixel centres at integers)."""
    H, W = img.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    fu = np.clip(u - u0, 0.0, 1.0)
    fv = np.clip(v - v0, 0.0, 1.0)
    a = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    b = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return a * (1 - fv) + b * fv


def sample_vertex_values(vertices: np.ndarray, T_cw: np.ndarray, K: np.ndarray, values: list[np.ndarray],
                         depths: list[np.ndarray], alphas: list[np.ndarray],
                         cfg: VertexSampling = VertexSampling()) -> tuple[np.ndarray, np.ndarray]:
    """(value [V] float64, views [V] int) for world-frame ``vertices`` [V, 3] from views with
    world-to-camera poses ``T_cw`` [N, 4, 4], each a float value image, z-depth and opacity [H, W]."""
    V = len(vertices)
    acc = np.zeros(V)
    cnt = np.zeros(V, np.int64)
    if V == 0:
        return acc, cnt
    P = np.asarray(vertices, np.float64)
    for T, val, dep, alp in zip(T_cw, values, depths, alphas):
        H, W = dep.shape
        Xc = P @ T[:3, :3].T + T[:3, 3]
        z = Xc[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
        inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        if not inside.any():
            continue
        ui = np.rint(u[inside]).astype(np.int64)
        vi = np.rint(v[inside]).astype(np.int64)
        zr = dep[vi, ui]
        ok = (alp[vi, ui] >= cfg.min_alpha) & (zr > 0) & (np.abs(z[inside] - zr) <= cfg.depth_rel_tol * zr)
        idx = np.nonzero(inside)[0][ok]
        acc[idx] += _bilinear(np.asarray(val, np.float64), u[idx], v[idx])
        cnt[idx] += 1
    out = np.where(cnt > 0, acc / np.maximum(cnt, 1), np.nan)
    seen = cnt > 0
    if seen.any() and not seen.all():
        from scipy.spatial import cKDTree

        _, j = cKDTree(P[seen]).query(P[~seen], k=1)
        out[~seen] = out[seen][j]
    elif not seen.any():
        out[:] = 0.0
    return out, cnt
