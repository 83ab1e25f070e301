"""``tomgs mesh``: TSDF fusion of rendered map depth over the mapped keyframes, pymeshlab
clean-up and decimation -> ``WS/mesh/mesh.ply``; with ``poisson`` also a screened-Poisson mesh
from the Gaussian centres (normals = shortest axis) -> ``WS/mesh/mesh_poisson.ply``.

A radiometric map (``WS/map/radiometry.json``) gives the mesh per-vertex ``counts`` (and
``kelvin`` when calibrated) sampled at float precision from the rendered map value
(:func:`~tomgs_recon.mesh.attributes.sample_vertex_values`), and vertex colours from ``colormap``
over the map's value range; other maps keep the TSDF's fused gray."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from tomgs_formats.frames import read_camera
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.meshes import write_mesh_ply
from tomgs_formats.radiometry import read_radiometry
from tomgs_formats.workspace import Workspace, atomic_dir
from tomgs_recon.errors import TomgsError
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.mapping.raster import resolve
from tomgs_recon.mesh.attributes import VertexSampling, sample_vertex_values
from tomgs_recon.mesh.cleanup import CleanupConfig, clean_mesh, gaussian_normals, poisson_mesh
from tomgs_recon.mesh.tsdf import Mesh, TSDFConfig, fuse_tsdf
from tomgs_recon.stages.common import load_splats, load_trajectory, mapping_frame_indices
from tomgs_recon.stages.render import render_views
from tomgs_recon.stages import checks


@dataclass
class MeshConfig:
    tsdf: TSDFConfig = field(default_factory=TSDFConfig)
    """TSDF fusion"""
    cleanup: CleanupConfig = field(default_factory=CleanupConfig)
    """pymeshlab clean-up and decimation"""
    min_alpha: float = 0.7
    """rendered depth is used where the map is this opaque"""
    poisson: bool = False
    """also a screened-Poisson mesh from the Gaussian centres"""
    poisson_depth: int = 9
    """octree depth of the Poisson reconstruction"""
    backend: str = "auto"
    """rasterizer backend: auto | cpu | torch | gsplat"""
    colormap: str = "gray"
    """radiometric maps: vertex colour of the map's value (gray | inferno | ironbow | ...)"""
    depth_rel_tol: float = 0.03
    """radiometric vertex values: a view sees a vertex within this relative depth"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        from tomgs_recon.mapping.radiometry import COLORMAPS
        checks.within("min_alpha", self.min_alpha, 0.0, 1.0)
        checks.at_least("poisson_depth", self.poisson_depth, 1)
        checks.one_of("colormap", self.colormap, COLORMAPS)
        checks.positive("depth_rel_tol", self.depth_rel_tol)


def vertex_radiometry(mesh: Mesh, values, depths, alphas, T_cw: np.ndarray, K: np.ndarray, rad,
                      cfg: MeshConfig) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """(vertex colours [V, 3], extra properties ``counts`` [+ ``kelvin``], figures) of a mesh of a
    radiometric map with ``rad`` (:class:`~tomgs_recon.mapping.radiometry.Radiometry`)."""
    from tomgs_recon.mapping.radiometry import colormap

    v, seen = sample_vertex_values(mesh.vertices, T_cw, K, values, depths, alphas,
                                   VertexSampling(cfg.depth_rel_tol, cfg.min_alpha))
    extra = {"counts": rad.to_counts(v)}
    if rad.calibrated:
        extra["kelvin"] = rad.to_kelvin(extra["counts"])
    cols = colormap(v, cfg.colormap).astype(np.float64)
    figs = {"vertices_seen_fraction": float((seen > 0).mean()) if len(seen) else 0.0,
            "vertex_counts_range": [float(extra["counts"].min()), float(extra["counts"].max())] if len(v) else []}
    return cols, extra, figs


def trim_to_points(mesh: Mesh, points: np.ndarray, factor: float = 3.0) -> Mesh:
    """Drop Poisson faces far from the input points (> factor x median point spacing)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    spacing = np.median(tree.query(points, k=2)[0][:, 1])
    d, _ = tree.query(mesh.vertices, k=1)
    keep_v = d <= factor * max(spacing, 1e-9)
    keep_f = keep_v[mesh.faces].all(1)
    faces = mesh.faces[keep_f]
    used = np.unique(faces)
    remap = -np.ones(len(mesh.vertices), np.int64)
    remap[used] = np.arange(len(used))
    cols = mesh.colors[used] if mesh.colors is not None else None
    return Mesh(mesh.vertices[used], remap[faces].astype(np.int32), cols)


def run(ws: Workspace, cfg: MeshConfig, force: bool = False) -> StageResult:
    cfg.check()
    inputs = [ws.splats_ply, ws.trajectory_txt, ws.camera_json, ws.keyframes_json]
    if ws.radiometry_json.exists():
        inputs.append(ws.radiometry_json)

    def work() -> dict:
        cam = read_camera(ws)
        backend, device = resolve(cfg.backend)
        splats = load_splats(ws, device)
        _, T_all = load_trajectory(ws)
        idx = mapping_frame_indices(ws)
        T_cw = T_all[idx]
        target, rad_doc = read_radiometry(ws.radiometry_json)
        depths, grays, values, alphas = [], [], [], []
        for v, d, a, _ in render_views(splats, T_cw, cam, backend, 0.0, as_float=True):
            depths.append(np.where(a >= cfg.min_alpha, d, 0.0).astype(np.float32))
            grays.append((v * 255.0 + 0.5).astype(np.uint8))
            if rad_doc is not None:
                values.append(v)
                alphas.append(a)
        mesh = fuse_tsdf(depths, grays, T_cw, cam.K, cfg.tsdf)
        raw_v, raw_f = len(mesh.vertices), len(mesh.faces)
        if raw_f == 0:
            raise TomgsError(f"TSDF fusion of {len(idx)} views produced an empty mesh "
                             "(map too transparent? lower --min-alpha or check the map)")
        mesh = clean_mesh(mesh, cfg.cleanup)
        figs = {"views": len(idx), "tsdf_vertices": raw_v, "tsdf_faces": raw_f,
                "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), "target": target}
        colors, extra = mesh.colors, None
        if rad_doc is not None:
            from tomgs_recon.mapping.radiometry import Radiometry

            colors, extra, rfigs = vertex_radiometry(mesh, values, depths, alphas, T_cw, cam.K,
                                                     Radiometry(**rad_doc), cfg)
            figs.update(rfigs, vertex_properties=sorted(extra))
        with atomic_dir(ws.mesh_dir) as out:
            write_mesh_ply(out / ws.mesh_ply.name, mesh.vertices, mesh.faces, colors, extra)
            if cfg.poisson:
                means = splats["means"].cpu().numpy().astype(np.float64)
                keep = splats["opacities"].cpu().numpy() > 0.3
                n = gaussian_normals(splats["quats"].cpu().numpy()[keep], splats["scales"].cpu().numpy()[keep],
                                     means[keep], invert_pose(T_cw)[:, :3, 3])
                pm = trim_to_points(poisson_mesh(means[keep], n, cfg.poisson_depth), means[keep])
                pm = clean_mesh(pm, cfg.cleanup)
                write_mesh_ply(out / ws.mesh_poisson_ply.name, pm.vertices, pm.faces, None)
                figs.update(poisson_vertices=int(len(pm.vertices)), poisson_faces=int(len(pm.faces)))
        return figs

    return run_stage(ws, "mesh", asdict(cfg), inputs, [ws.mesh_ply], work, force=force)
