"""TSDF fusion of depth maps with open3d (legacy ScalableTSDFVolume, open3d 0.19).

open3d 0.20's legacy TSDF extracts empty meshes (see docs/packages.md §3.3); the project pins 0.19.
Defaults follow 2DGS's bounded mesh extraction: ``sdf_trunc = 5 * voxel``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TSDFConfig:
    voxel: float | None = None
    """voxel size; None = scene extent / 192"""
    trunc_voxels: float = 5.0
    """sdf_trunc = trunc_voxels * voxel (2DGS: 5)"""
    depth_trunc: float | None = None
    """max depth integrated; None = 99th percentile of valid depth x 1.05"""


@dataclass
class Mesh:
    vertices: np.ndarray
    """(V, 3) float64"""
    faces: np.ndarray
    """(F, 3) int32"""
    colors: np.ndarray | None = None
    """(V, 3) float in [0, 1]"""


def auto_voxel(depths: list[np.ndarray], T_cw: np.ndarray, K: np.ndarray, divisions: int = 192) -> float:
    """Voxel size from the extent of the back-projected valid depth (subsampled)."""
    pts = []
    for d, T in zip(depths, T_cw):
        v, u = np.nonzero(d[::4, ::4] > 0)
        if len(u) == 0:
            continue
        z = d[::4, ::4][v, u]
        x = (u * 4 - K[0, 2]) / K[0, 0] * z
        y = (v * 4 - K[1, 2]) / K[1, 1] * z
        pc = np.stack([x, y, z], 1)
        R, t = T[:3, :3], T[:3, 3]
        pts.append((pc - t) @ R)  # camera -> world
    if not pts:
        raise ValueError("TSDF fusion: no valid depth in any view")
    P = np.concatenate(pts)
    lo, hi = np.percentile(P, 2, axis=0), np.percentile(P, 98, axis=0)
    return float(max(np.max(hi - lo), 1e-6) / divisions)


def fuse_tsdf(depths: list[np.ndarray], grays: list[np.ndarray], T_cw: np.ndarray, K: np.ndarray,
              cfg: TSDFConfig = TSDFConfig()) -> Mesh:
    """Integrate z-depth maps (0 = invalid) seen from world-to-camera poses into a mesh."""
    import open3d as o3d

    H, W = depths[0].shape
    voxel = cfg.voxel or auto_voxel(depths, T_cw, K)
    valid = np.concatenate([d[d > 0] for d in depths])
    depth_trunc = cfg.depth_trunc or float(np.percentile(valid, 99) * 1.05) if len(valid) else 1.0
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=cfg.trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for d, g, T in zip(depths, grays, T_cw):
        color = o3d.geometry.Image(np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2)))
        depth = o3d.geometry.Image(np.ascontiguousarray(d.astype(np.float32)))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth, depth_scale=1.0, depth_trunc=depth_trunc, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.asarray(T, dtype=np.float64))
    m = vol.extract_triangle_mesh()
    cols = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
    return Mesh(np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int32), cols)
