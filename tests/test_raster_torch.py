"""Reference (torch) rasterizer: analytic footprint, finite-difference gradients, depth, culling."""
import numpy as np
import pytest
import torch

from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import quat_wxyz_to_matrix
from tomgs_recon.mapping.raster import (AbsGradBuffer, RasterConfig, project_gaussians, random_scene,
                                        rasterize, resolve_backend)
from tomgs_recon.mapping.raster_torch import composite_torch

W, H = 40, 32
K = np.array([[50.0, 0, 19.5], [0, 50.0, 15.5], [0, 0, 1]])


def _leaf(*xs):
    return [x.clone().detach().requires_grad_(True) for x in xs]


def test_single_gaussian_analytic_footprint():
    mean = np.array([0.1, -0.05, 3.0])
    q = np.array([0.9, 0.2, -0.3, 0.1])
    s = np.array([0.08, 0.04, 0.02])
    o = 0.8
    T = np.eye(4)
    T[:3, 3] = [0.02, 0.01, 0.5]          # non-trivial pose
    T[:3, :3] = quat_wxyz_to_matrix(np.array([0.99, 0.05, 0.0, 0.1]))
    out = rasterize(torch.tensor(mean[None]), torch.tensor(q[None]), torch.tensor(s[None]), torch.tensor([o]),
                    torch.tensor([1.0]), T, K, W, H, backend="torch")
    # independent numpy EWA: Sigma2 = J R Sigma R^T J^T + 0.3 I
    Rq = quat_wxyz_to_matrix(q)
    S3 = Rq @ np.diag(s ** 2) @ Rq.T
    pc = T[:3, :3] @ mean + T[:3, 3]
    x, y, z = pc
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    J = np.array([[fx / z, 0, -fx * x / z ** 2], [0, fy / z, -fy * y / z ** 2]])
    S2 = J @ T[:3, :3] @ S3 @ T[:3, :3].T @ J.T + 0.3 * np.eye(2)
    mu = np.array([fx * x / z + cx, fy * y / z + cy])
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    d = np.stack([uu - mu[0], vv - mu[1]], -1)
    m = np.einsum("hwi,ij,hwj->hw", d, np.linalg.inv(S2), d)
    a = np.minimum(o * np.exp(-0.5 * m), 0.999)
    a[a < 1 / 255] = 0
    np.testing.assert_allclose(out.alpha.numpy(), a, atol=1e-6)
    np.testing.assert_allclose(out.gray.numpy(), a, atol=1e-6)                 # gray 1, bg 0
    np.testing.assert_allclose(out.means2d.detach().numpy()[0], mu, atol=1e-9)
    np.testing.assert_allclose(out.depth.numpy()[a > 0], z, rtol=1e-9)
    assert (out.depth.numpy()[a == 0] == 0).all()
    assert out.radii.item() == int(np.ceil(3.33 * np.sqrt(S2.diagonal().max())))
    assert a.max() > 0.5 and (a == 0).sum() > 100                              # footprint inside image


def fd_check(f, inputs, eps=1e-6, rtol=1e-5, atol=1e-7):
    """Central finite differences of the scalar f(*inputs) vs autograd, for every input element."""
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    grads = torch.autograd.grad(f(*inputs), inputs, allow_unused=True)
    for k, x in enumerate(inputs):
        ana = torch.zeros_like(x) if grads[k] is None else grads[k]
        num = torch.zeros_like(x)
        flat = num.view(-1)
        with torch.no_grad():
            for i in range(x.numel()):
                xp = [y.detach().clone() for y in inputs]
                xp[k].view(-1)[i] += eps
                lp = f(*xp)
                xp[k].view(-1)[i] -= 2 * eps
                flat[i] = (lp - f(*xp)) / (2 * eps)
        torch.testing.assert_close(ana, num, rtol=rtol, atol=atol, msg=f"input {k}")


def _loss_weights(h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(h, w, generator=g, dtype=torch.float64) for _ in range(3)]


def test_torch_gradients_match_finite_differences():
    sc = random_scene(6, 24, 20, seed=3, dtype=torch.float64, px_sigma=(1.5, 4.0), focal=30.0)
    T, Kt = sc[5], sc[6]
    w1, w2, w3 = _loss_weights(20, 24)

    def f(means, quats, scales, opac, gray, bg):
        o = rasterize(means, quats, scales, opac, gray, T, Kt, 24, 20, backend="torch", bg=bg)
        return (o.gray * w1).sum() + (o.depth * w2).sum() + (o.alpha * w3).sum()

    fd_check(f, [*sc[:5], torch.tensor(0.3, dtype=torch.float64)])


def test_means2d_and_conic_gradients_match_finite_differences():
    """The compositor alone, with 2-D means/conics as leaves (checks means2d.grad semantics)."""
    sc = random_scene(5, 24, 20, seed=5, dtype=torch.float64, px_sigma=(1.5, 3.0), focal=30.0)
    cfg = RasterConfig()
    proj = project_gaussians(*sc[:3], sc[5], sc[6], 24, 20, cfg)
    m2, con, dep = _leaf(proj.means2d, proj.conics, proj.depths)
    opac, gray = _leaf(sc[3], sc[4])

    w1, w2, w3 = _loss_weights(20, 24, seed=1)

    def f(m2, con, dep, opac, gray):
        p = type(proj)(means2d=m2, conics=con, depths=dep, cov2d=proj.cov2d, radius_xy=proj.radius_xy,
                       valid=proj.valid)
        c, d, a = composite_torch(p, opac, gray, 24, 20, cfg, AbsGradBuffer(5, torch.float64))
        return (c * w1).sum() + (d * w2).sum() + (a * w3).sum()

    fd_check(f, [m2, con, dep, opac, gray])
    # rasterize() exposes the same gradient on out.means2d
    means, quats, scales = _leaf(*sc[:3])
    out = rasterize(means, quats, scales, sc[3], sc[4], sc[5], sc[6], 24, 20, backend="torch")
    wimg = torch.rand(20, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (out.gray * wimg).sum().backward()
    p = type(proj)(means2d=m2, conics=proj.conics.detach(), depths=proj.depths.detach(),
                   cov2d=proj.cov2d, radius_xy=proj.radius_xy, valid=proj.valid)
    c, _, _ = composite_torch(p, sc[3], sc[4], 24, 20, cfg, AbsGradBuffer(5, torch.float64))
    g_ref, = torch.autograd.grad((c * wimg).sum(), m2)
    torch.testing.assert_close(out.means2d.grad, g_ref, rtol=1e-10, atol=1e-12)


K_PLANE = np.array([[150.0, 0, 19.5], [0, 150.0, 15.5], [0, 0, 1]])


def _plane_gaussians(tilt: float, depth: float = 2.0, n_side: int = 60, ext: float = 0.5):
    """Dense, opaque, flat Gaussians on the plane z = depth + tan(tilt) * x (camera frame)."""
    xs = np.linspace(-ext, ext, n_side)
    X, Y = np.meshgrid(xs, xs * 0.9)
    means = np.stack([X, Y, depth + np.tan(tilt) * X], -1).reshape(-1, 3)
    sp = 0.7 * (xs[1] - xs[0])
    # rotate the Gaussian's flat local z axis onto the plane normal (rotation about y by -tilt)
    q = np.array([np.cos(-tilt / 2), 0, np.sin(-tilt / 2), 0])
    n = len(means)
    return (torch.tensor(means), torch.tensor(np.tile(q, (n, 1))),
            torch.tensor(np.tile([sp / np.cos(tilt), sp, 1e-4], (n, 1))),
            torch.full((n,), 0.99, dtype=torch.float64), torch.rand(n, dtype=torch.float64))


@pytest.mark.parametrize("tilt", [0.0, 0.5])
def test_plane_depth(tilt):
    out = rasterize(*_plane_gaussians(tilt), np.eye(4), K_PLANE, W, H, backend="torch")
    alpha, depth = out.alpha.numpy(), out.depth.numpy()
    assert alpha.min() > 0.99
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    xr = (uu - K_PLANE[0, 2]) / K_PLANE[0, 0]   # ray x/z; plane z = d + t x  =>  z = d / (1 - t xr)
    z_true = 2.0 / (1.0 - np.tan(tilt) * xr)
    if tilt == 0.0:
        np.testing.assert_allclose(depth, 2.0, rtol=1e-9)
    else:
        # per-pixel z within 0.75 % (residual = front-to-back bias over the 0.3 px^2 blur footprint)
        assert np.abs(depth - z_true).max() < 0.0075 * z_true.min()
        assert np.corrcoef(depth.ravel(), z_true.ravel())[0, 1] > 0.999


def test_culling_behind_camera_and_near_plane():
    means = torch.tensor([[0.0, 0, -1.0], [0.0, 0, 0.005], [0.0, 0, 2.0], [50.0, 0, 2.0]])
    n = len(means)
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    scales = torch.full((n, 3), 0.05)
    out = rasterize(means, quats, scales, torch.full((n,), 0.9), torch.ones(n), np.eye(4), K, W, H,
                    backend="torch")
    assert out.radii.tolist()[:2] == [0, 0] and out.radii[2] > 0 and out.radii[3] == 0
    only = rasterize(means[2:3], quats[2:3], scales[2:3], torch.full((1,), 0.9), torch.ones(1),
                     np.eye(4), K, W, H, backend="torch")
    torch.testing.assert_close(out.gray, only.gray)
    torch.testing.assert_close(out.depth, only.depth)


def test_empty_scene_and_background():
    e = torch.zeros((0, 3), requires_grad=True)
    out = rasterize(e, torch.zeros((0, 4)), torch.zeros((0, 3)), torch.zeros(0), torch.zeros(0),
                    np.eye(4), K, W, H, backend="torch", bg=0.25)
    assert out.gray.shape == (H, W) and torch.all(out.gray == 0.25)
    assert torch.all(out.alpha == 0) and torch.all(out.depth == 0)
    assert out.means2d.shape == (0, 2) and out.radii.shape == (0,) and out.absgrad().shape == (0, 2)


def test_absgrad_bounds_and_equality():
    sc = random_scene(30, W, H, seed=7, px_sigma=(1.0, 3.0), focal=50.0)
    means, quats, scales, opac, gray = _leaf(*sc[:5])
    out = rasterize(means, quats, scales, opac, gray, sc[5], sc[6], W, H, backend="torch")
    wimg = torch.randn(H, W, generator=torch.Generator().manual_seed(0))
    ((out.gray - 0.5) * wimg).sum().backward()
    ag, g = out.absgrad(), out.means2d.grad
    assert (ag >= g.abs() - 1e-6).all() and (ag > g.abs() + 1e-4).any()
    # single axis-aligned Gaussian, loss only on pixels right of and below its centre: every
    # per-pixel contribution to d/dmx and d/dmy has the same sign -> |signed| == abs
    m = torch.tensor([[0.0, 0.0, 2.0]], requires_grad=True)
    out = rasterize(m, torch.tensor([[1.0, 0, 0, 0]]), torch.tensor([[0.1, 0.06, 0.05]]),
                    torch.tensor([0.7]), torch.tensor([1.0]), np.eye(4), K, W, H, backend="torch")
    mx, my = out.means2d[0].tolist()
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = ((uu > mx) & (vv > my)).float()
    (out.gray * mask).sum().backward()
    torch.testing.assert_close(out.absgrad(), out.means2d.grad.abs())
    assert out.absgrad().min() > 0


def test_bad_input_and_backend_names():
    with pytest.raises(InputError):
        rasterize(torch.zeros(3, 3), torch.zeros(2, 4), torch.zeros(3, 3), torch.zeros(3), torch.zeros(3),
                  np.eye(4), K, W, H, backend="torch")
    with pytest.raises(InputError):
        resolve_backend("vulkan")
    assert resolve_backend("auto", "cpu") == "cpu"
