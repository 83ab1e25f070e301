"""Standard 3DGS PLY: exact header bytes, plyfile read-back, round trip, compact variant."""
import numpy as np
import pytest
from plyfile import PlyData

from tomgs_formats.splat_ply import SH_C0, read_splat_ply, splat_property_names, write_splat_ply
from tomgs_recon.errors import InputError


def _gaussians(n=11, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return dict(means=rng.normal(size=(n, 3)), quats_wxyz=q / np.linalg.norm(q, axis=1, keepdims=True),
                log_scales=rng.normal(size=(n, 3)) - 3, opacity_logits=rng.normal(size=n),
                gray=rng.uniform(0, 1, n))


def _expected_header(n, names):
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property float {k}" for k in names]
    lines += ["end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def test_full_layout_header_exact(tmp_path):
    g = _gaussians()
    p = tmp_path / "s.ply"
    write_splat_ply(p, **g)
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(45)]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert len(names) == 62 and splat_property_names() == names
    raw = p.read_bytes()
    hdr = _expected_header(11, names)
    assert raw[: len(hdr)] == hdr
    assert len(raw) == len(hdr) + 11 * 62 * 4  # 248 bytes per Gaussian, no padding
    # body is little-endian float32 rows in that order
    body = np.frombuffer(raw[len(hdr):], dtype="<f4").reshape(11, 62)
    np.testing.assert_allclose(body[:, 0:3], g["means"], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(body[:, 3:6], 0)
    np.testing.assert_allclose(body[:, 6], (g["gray"] - 0.5) / 0.28209479177387814, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(body[:, 9:54], 0)
    np.testing.assert_allclose(body[:, 54], g["opacity_logits"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(body[:, 58:62], g["quats_wxyz"], rtol=1e-6, atol=1e-6)


def test_plyfile_reads_it_and_round_trip(tmp_path):
    g = _gaussians(20, 1)
    p = tmp_path / "s.ply"
    write_splat_ply(p, **g)
    ply = PlyData.read(str(p))
    v = ply["vertex"]
    assert v.count == 20 and ply.byte_order == "<" and not ply.text
    assert all(prop.val_dtype in ("f4", "<f4", "float32") or np.dtype(prop.val_dtype) == np.float32
               for prop in v.properties)
    for i in range(3):
        np.testing.assert_allclose(v[f"f_dc_{i}"], (g["gray"] - 0.5) / SH_C0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v["scale_1"], g["log_scales"][:, 1], rtol=1e-6)
    d = read_splat_ply(p)
    np.testing.assert_allclose(d["means"], g["means"], atol=1e-6)
    np.testing.assert_allclose(d["quats"], g["quats_wxyz"], atol=1e-6)
    np.testing.assert_allclose(d["log_scales"], g["log_scales"], atol=1e-6)
    np.testing.assert_allclose(d["opacity_logits"], g["opacity_logits"], atol=1e-6)
    np.testing.assert_allclose(d["gray"], g["gray"], atol=1e-6)


def test_compact_layout(tmp_path):
    g = _gaussians(5, 2)
    p = tmp_path / "c.ply"
    write_splat_ply(p, **g, compact=True)
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
    raw = p.read_bytes()
    hdr = _expected_header(5, names)
    assert raw[: len(hdr)] == hdr and len(raw) == len(hdr) + 5 * len(names) * 4
    d = read_splat_ply(p)
    np.testing.assert_allclose(d["gray"], g["gray"], atol=1e-6)
    np.testing.assert_allclose(d["means"], g["means"], atol=1e-6)


def test_not_a_splat_ply(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(InputError, match="missing properties"):
        read_splat_ply(p)
    q = tmp_path / "junk.ply"
    q.write_bytes(b"garbage")
    with pytest.raises(InputError, match="junk.ply"):
        read_splat_ply(q)
