"""3DGS PLY: exact header bytes, plyfile read-back, round trip, SH-degree-0 default, extra properties."""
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
    write_splat_ply(p, **g, layout="full")
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(45)]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert len(names) == 62 and splat_property_names("full") == names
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


def test_default_layout_is_sh_degree_0(tmp_path):
    g = _gaussians(5, 2)
    p = tmp_path / "c.ply"
    write_splat_ply(p, **g)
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


def test_extra_properties_read_back_and_ignored_by_strict_loaders(tmp_path):
    """Radiometric values as extra vertex properties: plyfile reads them back, the SuperSplat
    header rules and a graphdeco-style loader accept the file and ignore them."""
    from _independent_readers import check_supersplat_header, graphdeco_style_load

    g = _gaussians(9, 3)
    counts = np.linspace(7000, 9000, 9)
    kelvin = 0.04 * counts + 10.0
    for layout, sh in (("dc", 0), ("full", 3)):
        p = tmp_path / f"{layout}.ply"
        write_splat_ply(p, **g, layout=layout, extra={"counts": counts, "kelvin": kelvin},
                        comments=["tomgs radiometry: test"])
        v = PlyData.read(str(p))["vertex"]
        np.testing.assert_allclose(v["counts"], counts, rtol=1e-6)
        np.testing.assert_allclose(v["kelvin"], kelvin, rtol=1e-6)
        info = check_supersplat_header(p)
        assert info["props"][-2:] == ["counts", "kelvin"]
        loaded = graphdeco_style_load(p, max_sh_degree=sh)
        np.testing.assert_allclose(loaded["xyz"], g["means"], atol=1e-6)
        np.testing.assert_allclose(loaded["rot"], g["quats_wxyz"], atol=1e-6)
        np.testing.assert_allclose(loaded["scale"], g["log_scales"], atol=1e-6)
        assert loaded["f_rest"].shape == (9, 3 * (sh + 1) ** 2 - 3)
        d = read_splat_ply(p)
        assert d["layout"] == layout and d["comments"] == ["tomgs radiometry: test"]
        np.testing.assert_allclose(d["extra"]["kelvin"], kelvin, rtol=1e-6)
    # the consequence documented in the README: graphdeco at its default SH degree 3 refuses the
    # degree-0 file (it must be loaded with sh_degree 0, or exported with --layout full)
    with pytest.raises(AssertionError):
        graphdeco_style_load(tmp_path / "dc.ply", max_sh_degree=3)
    assert (tmp_path / "dc.ply").stat().st_size < 0.4 * (tmp_path / "full.ply").stat().st_size


def test_writer_refuses_non_finite_values_and_colliding_names(tmp_path):
    g = _gaussians(4, 4)
    g["opacity_logits"][2] = np.nan
    with pytest.raises(ValueError, match="non-finite opacity"):
        write_splat_ply(tmp_path / "a.ply", **g)
    g = _gaussians(4, 4)
    with pytest.raises(ValueError, match="non-finite property kelvin"):
        write_splat_ply(tmp_path / "b.ply", **g, extra={"kelvin": [1, np.inf, 2, 3]})
    for bad in ("rot_extra", "scale_counts", "f_rest_x", "opacity", "nx"):
        with pytest.raises(ValueError, match="graphdeco"):
            write_splat_ply(tmp_path / "c.ply", **g, extra={bad: np.zeros(4)})
    assert not any(tmp_path.iterdir())


def test_rgb_colour_map_in_dc_channels(tmp_path):
    g = _gaussians(6, 5)
    rgb = np.random.default_rng(0).uniform(0, 1, (6, 3))
    p = tmp_path / "rgb.ply"
    write_splat_ply(p, **g, rgb=rgb)
    v = PlyData.read(str(p))["vertex"]
    for i in range(3):
        np.testing.assert_allclose(0.5 + SH_C0 * np.asarray(v[f"f_dc_{i}"]), rgb[:, i], atol=1e-6)


def test_model_ply_arrays_drop_non_finite_gaussians():
    import torch

    from tomgs_recon.mapping.gaussians import GaussianModel

    m = GaussianModel.from_points(np.zeros((5, 3)) + [0, 0, 2], np.full(5, 0.5), np.full(5, 0.01))
    with torch.no_grad():
        m.opacity_logits[1] = float("nan")
        m.means[3, 0] = float("inf")
    d = m.to_ply_arrays()
    assert len(d["means"]) == 3 and all(np.isfinite(v).all() for v in d.values())
