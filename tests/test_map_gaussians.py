"""Gaussian spawning from proxy depth and the model's PLY/state conversions."""
import numpy as np
import torch

from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.mapping.gaussians import GaussianModel, neighbour_scales, spawn_from_depth


def test_spawn_unprojects_subsampled_pixels_onto_the_depth():
    cam = PinholeCamera(50.0, 50.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    valid = np.ones_like(depth, bool)
    valid[:, :32] = False                                   # only the right half may spawn
    img = np.tile(np.linspace(0, 1, 64, dtype=np.float32), (48, 1))
    T_wc = np.eye(4)
    T_wc[:3, 3] = [1.0, 0.0, 0.0]                          # camera at x = 1
    m = spawn_from_depth(img, depth, valid, T_wc, cam.K, downsample=4, rng=np.random.default_rng(0), kf_id=3)
    assert len(m) == round(32 * 48 / 4)
    p = m.means.numpy()
    assert np.allclose(p[:, 2], 2.0, atol=1e-5)            # on the plane z = 2 (world = camera + x offset)
    u = (p[:, 0] - 1.0) / 2.0 * cam.fx + cam.cx
    assert u.min() >= 31.5                                  # right half only
    np.testing.assert_allclose(m.gray.numpy(), np.round(u) / 63.0, atol=1e-5)   # gray sampled at the pixel
    assert torch.allclose(m.opacities, torch.full((len(m),), 0.5))
    assert torch.all(m.kf_id == 3) and torch.allclose(m.quats[:, 0], torch.ones(len(m)))
    s = m.scales.numpy()
    assert np.allclose(s[:, 0], s[:, 1]) and np.allclose(s[:, 0], s[:, 2])   # isotropic
    foot = 2.0 / cam.fx                                     # 1 px at z = 2
    assert 0.5 * foot <= np.median(s[:, 0]) <= 4 * foot     # ~ neighbour spacing (about 2 px at 1/4)


def test_neighbour_scales_regular_grid():
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    xyz = np.concatenate([g * 0.1, np.zeros((100, 1))], 1)
    s = neighbour_scales(xyz)
    assert np.allclose(np.median(s), 0.1, rtol=1e-6)        # 3 nearest at distance 0.1 on a grid


def test_state_dict_roundtrip_and_device_copy():
    m = GaussianModel.from_points(np.random.default_rng(0).normal(size=(5, 3)), np.full(5, 0.3),
                                  np.full(5, 0.01), kf_id=2)
    m2 = GaussianModel.from_state_dict(m.state_dict())
    for k in ("means", "quats", "log_scales", "opacity_logits", "gray", "kf_id"):
        assert torch.equal(getattr(m, k), getattr(m2, k))
    assert torch.equal(m.to("cpu").means, m.means)
    d = m.to_ply_arrays()
    assert d["gray"].dtype == np.float32 and np.allclose(d["gray"], 0.3)
