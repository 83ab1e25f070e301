"""Mesh clean-up and Poisson reconstruction with pymeshlab."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tomgs_recon.mesh.tsdf import Mesh


@dataclass
class CleanupConfig:
    min_component_percent: float = 5.0
    """drop components whose diameter < this % of the bbox diagonal"""
    min_component_faces: int = 50
    """and components with fewer faces (2DGS keeps >= 50)"""
    target_faces: int = 200_000
    """quadric edge-collapse decimation target (0 = off)"""


def _to_ms(mesh: Mesh):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    kw = {}
    if mesh.colors is not None and len(mesh.colors) == len(mesh.vertices):
        kw["v_color_matrix"] = np.concatenate([mesh.colors, np.ones((len(mesh.colors), 1))], 1)
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces, **kw))
    return ms


def _from_ms(ms) -> Mesh:
    m = ms.current_mesh()
    cols = m.vertex_color_matrix()[:, :3] if m.has_vertex_color() else None
    return Mesh(m.vertex_matrix().copy(), m.face_matrix().astype(np.int32), cols)


def clean_mesh(mesh: Mesh, cfg: CleanupConfig = CleanupConfig()) -> Mesh:
    """Remove small components, duplicate/null faces, unreferenced vertices; then decimate."""
    import pymeshlab

    if len(mesh.faces) == 0:
        return mesh
    ms = _to_ms(mesh)
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_connected_component_by_diameter(
        mincomponentdiag=pymeshlab.PercentageValue(cfg.min_component_percent))
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=cfg.min_component_faces)
    ms.meshing_remove_unreferenced_vertices()
    if cfg.target_faces and ms.current_mesh().face_number() > cfg.target_faces:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=cfg.target_faces, preservenormal=True)
        ms.meshing_remove_unreferenced_vertices()
    return _from_ms(ms)


def gaussian_normals(quats_wxyz: np.ndarray, scales: np.ndarray, means: np.ndarray,
                     cam_centres: np.ndarray) -> np.ndarray:
    """Each Gaussian's shortest axis as its normal, flipped to face the nearest camera centre."""
    from tomgs_recon.geometry.camera import quat_wxyz_to_matrix

    R = quat_wxyz_to_matrix(quats_wxyz)                       # (N, 3, 3), columns = local axes
    k = np.argmin(scales, axis=1)
    n = R[np.arange(len(R)), :, k]                            # (N, 3)
    d2 = ((means[:, None, :] - cam_centres[None, :, :]) ** 2).sum(-1) if len(cam_centres) < 512 else None
    nearest = cam_centres[np.argmin(d2, axis=1)] if d2 is not None else cam_centres.mean(0)[None]
    to_cam = nearest - means
    flip = (n * to_cam).sum(1) < 0
    n[flip] *= -1
    return n


def poisson_mesh(points: np.ndarray, normals: np.ndarray, depth: int = 9) -> Mesh:
    """Screened Poisson surface from oriented points (pymeshlab)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points.astype(np.float64), v_normals_matrix=normals.astype(np.float64)))
    ms.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True)
    return _from_ms(ms)
