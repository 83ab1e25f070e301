"""Mesh cores: TSDF fusion of known depth recovers the surface; cleanup removes debris; Poisson."""
from __future__ import annotations

import numpy as np
from plyfile import PlyData

from tomgs_formats.meshes import read_mesh_ply, write_mesh_ply
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.mesh.cleanup import CleanupConfig, clean_mesh, gaussian_normals, poisson_mesh
from tomgs_recon.mesh.tsdf import Mesh, TSDFConfig, fuse_tsdf


def _views(n=4, z=2.0):
    cam = PinholeCamera(80.0, 80.0, 39.5, 31.5, 80, 64)
    T = []
    for k in range(n):
        Tk = np.eye(4)
        Tk[0, 3] = -0.1 * k     # camera moves +x (world-to-camera translation)
        T.append(Tk)
    depths = [np.full((64, 80), z, np.float32) for _ in range(n)]
    grays = [np.full((64, 80), 128, np.uint8) for _ in range(n)]
    return cam, np.stack(T), depths, grays


def test_tsdf_recovers_plane_depth():
    cam, T, depths, grays = _views()
    mesh = fuse_tsdf(depths, grays, T, cam.K, TSDFConfig(voxel=0.02))
    assert len(mesh.faces) > 500
    z = mesh.vertices[:, 2]
    assert np.median(np.abs(z - 2.0)) < 0.02      # the surface sits on the plane z = 2


def test_cleanup_removes_small_component_and_writes_ply(tmp_path):
    cam, T, depths, grays = _views()
    mesh = fuse_tsdf(depths, grays, T, cam.K, TSDFConfig(voxel=0.02))
    # add a tiny far-away triangle (debris)
    v = np.concatenate([mesh.vertices, [[10, 10, 10], [10.01, 10, 10], [10, 10.01, 10]]])
    f = np.concatenate([mesh.faces, [[len(mesh.vertices), len(mesh.vertices) + 1, len(mesh.vertices) + 2]]])
    dirty = Mesh(v, f.astype(np.int32), None)
    clean = clean_mesh(dirty, CleanupConfig(target_faces=300))
    assert clean.vertices[:, 0].max() < 5.0
    assert len(clean.faces) <= 330
    write_mesh_ply(tmp_path / "m.ply", clean.vertices, clean.faces, None)
    v2, f2 = read_mesh_ply(tmp_path / "m.ply")
    assert len(f2) == len(clean.faces)
    assert PlyData.read(str(tmp_path / "m.ply")).header.startswith("ply\nformat binary_little_endian")


def test_gaussian_normals_and_poisson_sphere():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    # flat Gaussians tangent to the sphere: shortest axis = radial direction
    z = np.array([0, 0, 1.0])
    quats = []
    for n in p:
        axis = np.cross(z, n); s = np.linalg.norm(axis); c = z @ n
        ang = np.arctan2(s, c)
        axis = axis / s if s > 1e-9 else np.array([1.0, 0, 0])
        quats.append([np.cos(ang / 2), *(np.sin(ang / 2) * axis)])
    scales = np.tile([0.05, 0.05, 0.001], (len(p), 1))
    normals = gaussian_normals(np.array(quats), scales, p, np.array([[0.0, 0.0, 0.0]]))
    assert np.all((normals * p).sum(1) < -0.99)          # oriented toward the camera at the centre
    m = poisson_mesh(p, -normals, depth=6)
    r = np.linalg.norm(m.vertices, axis=1)
    assert len(m.faces) > 100 and abs(np.median(r) - 1.0) < 0.05


def test_vertex_values_follow_the_rendered_value_and_skip_occluded_views():
    from tomgs_recon.mesh.attributes import VertexSampling, sample_vertex_values

    cam, T, depths, _ = _views(n=3)
    # value = world x / 2 on the plane z = 2 (camera k sits at world x = 0.1 k)
    vals = []
    for k in range(3):
        u = np.arange(80)[None, :].repeat(64, 0)
        x_cam = (u - cam.cx) / cam.fx * 2.0
        vals.append(((x_cam + 0.1 * k) / 2.0).astype(np.float32))
    alphas = [np.ones((64, 80), np.float32)] * 3
    P = np.array([[0.1, 0.05, 2.0], [0.3, -0.2, 2.0], [0.2, 0.1, 1.5]])   # the last is off the surface
    v, seen = sample_vertex_values(P, T, cam.K, vals, depths, alphas)
    np.testing.assert_allclose(v[:2], P[:2, 0] / 2.0, atol=1e-6)
    assert list(seen) == [3, 3, 0]
    assert v[2] == v[0]                      # unseen: the nearest seen vertex's value
    # a view whose rendered depth is nearer (an occluder) does not count
    occl = [d.copy() for d in depths]
    occl[1][:] = 1.0
    v2, seen2 = sample_vertex_values(P[:2], T, cam.K, vals, occl, alphas, VertexSampling(depth_rel_tol=0.03))
    assert list(seen2) == [2, 2]
    np.testing.assert_allclose(v2, P[:2, 0] / 2.0, atol=1e-6)


def test_mesh_ply_extra_properties_round_trip_and_reject_non_finite(tmp_path):
    import pytest

    cam, T, depths, grays = _views()
    mesh = fuse_tsdf(depths, grays, T, cam.K, TSDFConfig(voxel=0.05))
    c = np.linspace(7000, 7100, len(mesh.vertices))
    write_mesh_ply(tmp_path / "m.ply", mesh.vertices, mesh.faces, mesh.colors, {"counts": c, "kelvin": c / 18.0})
    v = PlyData.read(str(tmp_path / "m.ply"))["vertex"]
    np.testing.assert_allclose(v["counts"], c, rtol=1e-6)
    np.testing.assert_allclose(v["kelvin"], c / 18.0, rtol=1e-6)
    c[3] = np.nan
    with pytest.raises(ValueError, match="counts"):
        write_mesh_ply(tmp_path / "bad.ply", mesh.vertices, mesh.faces, None, {"counts": c})
    assert not (tmp_path / "bad.ply").exists()
