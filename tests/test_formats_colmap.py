"""COLMAP model writer/reader: pycolmap and an independent parser of graphdeco's binary layout."""


import numpy as np
import pycolmap
import pytest

from tomgs_formats.colmap import read_colmap_model, write_colmap_model
from tomgs_recon.errors import InputError
from _independent_readers import parse_cameras_bin as _parse_cameras_bin, parse_images_bin as _parse_images_bin, parse_points_bin as _parse_points_bin
from tomgs_recon.geometry.camera import PinholeCamera, invert_pose, quat_wxyz_to_matrix


def _scene(n=4, m=9, seed=0):
    rng = np.random.default_rng(seed)
    T_wc = np.tile(np.eye(4), (n, 1, 1))
    T_wc[:, :3, :3] = quat_wxyz_to_matrix(rng.normal(size=(n, 4)))
    T_wc[:, :3, 3] = rng.normal(size=(n, 3))
    cam = PinholeCamera(300.0, 302.0, 159.5, 127.5, 320, 256)
    names = [f"{i:06d}.png" for i in range(n)]
    return cam, names, invert_pose(T_wc), rng.normal(size=(m, 3)) * 4, rng.uniform(0, 1, m)


def test_binary_model_classic_layout(tmp_path):
    cam, names, T_cw, xyz, gray = _scene()
    d = tmp_path / "sparse" / "0"
    write_colmap_model(d, cam, names, T_cw, xyz, gray)
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (d / f).is_file()
    cams = _parse_cameras_bin(d / "cameras.bin")
    assert list(cams) == [1]
    w, h, (fx, fy, cx, cy) = cams[1]
    assert (w, h) == (320, 256)
    np.testing.assert_allclose([fx, fy, cx, cy], [300.0, 302.0, 160.0, 128.0])  # +0.5 px shift
    imgs = _parse_images_bin(d / "images.bin")
    assert sorted(imgs) == [1, 2, 3, 4]
    for k, iid in enumerate(sorted(imgs)):
        q, t, cid, name = imgs[iid]
        assert cid == 1 and name == names[k]
        np.testing.assert_allclose(quat_wxyz_to_matrix(np.array(q)), T_cw[k, :3, :3], atol=1e-9)
        np.testing.assert_allclose(t, T_cw[k, :3, 3], atol=1e-9)
    pts = _parse_points_bin(d / "points3D.bin")
    assert len(pts) == 9
    got = np.array([pts[k][0] for k in sorted(pts)])
    np.testing.assert_allclose(got, xyz, atol=1e-12)
    rgb = np.array([pts[k][1] for k in sorted(pts)])
    np.testing.assert_array_equal(rgb[:, 0], np.round(gray * 255).astype(int))
    np.testing.assert_array_equal(rgb[:, 0], rgb[:, 2])


def test_pycolmap_reads_binary_and_text(tmp_path):
    cam, names, T_cw, xyz, gray = _scene(3, 5, 1)
    rgb = (np.random.default_rng(3).uniform(0, 255, (5, 3))).astype(np.uint8)
    for text in (False, True):
        d = tmp_path / ("txt" if text else "bin")
        write_colmap_model(d, cam, names, T_cw, xyz, rgb, text=text)
        assert (d / ("cameras.txt" if text else "cameras.bin")).is_file()
        rec = pycolmap.Reconstruction(str(d))
        assert rec.num_images() == 3 and rec.num_points3D() == 5
        c = rec.cameras[1]
        np.testing.assert_allclose(c.params, [300.0, 302.0, 160.0, 128.0])
        for k, iid in enumerate(sorted(rec.images)):
            im = rec.images[iid]
            assert im.name == names[k]
            np.testing.assert_allclose(im.cam_from_world().matrix(), T_cw[k, :3, :4], atol=1e-9)
        m = read_colmap_model(d)
        assert m.camera == cam
        assert m.names == names
        np.testing.assert_allclose(m.T_cw, T_cw, atol=1e-9)
        np.testing.assert_allclose(m.points_xyz, xyz, atol=1e-9)
        np.testing.assert_array_equal(m.points_rgb, rgb)


def test_no_points_and_errors(tmp_path):
    cam, names, T_cw, _, _ = _scene(2)
    d = tmp_path / "m"
    write_colmap_model(d, cam, names, T_cw)
    m = read_colmap_model(d)
    assert m.points_xyz.shape == (0, 3) and len(m.names) == 2
    with pytest.raises(InputError, match="no COLMAP model"):
        read_colmap_model(tmp_path / "nothing")
    with pytest.raises(ValueError):
        write_colmap_model(tmp_path / "x", cam, names[:1], T_cw)


def test_reads_models_with_tracks(tmp_path):
    """A model with real tracks (as COLMAP's mapper writes them): the variable-length record path."""
    cam, names, T_cw, xyz, _ = _scene(2, 3, 4)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=320, height=256,
                                                    params=[300.0, 302.0, 160.0, 128.0]))
    for i in (1, 2):
        img = pycolmap.Image(name=names[i - 1], keypoints=np.full((3, 2), 10.0), camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(T_cw[i - 1, :3, :4])))
    colors = np.array([[10, 20, 30], [40, 50, 60], [70, 80, 90]], np.uint8)
    for k in range(3):
        tr = pycolmap.Track()
        for i in (1, 2)[: k + 1 if k < 2 else 2]:
            tr.add_element(i, k)
        rec.add_point3D(xyz[k], tr, colors[k])
    for text in (False, True):
        d = tmp_path / ("t" if text else "b")
        d.mkdir()
        rec.write_text(str(d)) if text else rec.write_binary(str(d))
        m = read_colmap_model(d)
        np.testing.assert_allclose(m.points_xyz, xyz, atol=1e-12)
        np.testing.assert_array_equal(m.points_rgb, colors)
        assert m.camera == cam and m.names == names[:2]
