"""numba cpu rasterizer vs the torch reference: values, gradients, absgrad; cache-dir fallback."""
import numpy as np
import pytest
import torch

from tomgs_recon.mapping.raster import rasterize, random_scene
from tomgs_recon.numba_cache import choose_cache_dir


def _run(backend, scene, w, h, bg, seed=0):
    dt = scene[0].dtype
    ins = [x.clone().requires_grad_(True) for x in scene[:5]]
    out = rasterize(*ins, scene[5], scene[6], w, h, backend=backend, bg=bg)
    g = torch.Generator().manual_seed(seed)
    wts = [torch.randn(h, w, generator=g, dtype=dt) for _ in range(3)]
    ((out.gray * wts[0]).sum() + (out.depth * wts[1]).sum() + (out.alpha * wts[2]).sum()).backward()
    vals = [out.gray, out.depth, out.alpha, out.depth_acc, out.means2d]
    grads = [out.means2d.grad, out.absgrad()] + [x.grad for x in ins]
    return [v.detach() for v in vals], grads, out.radii


@pytest.mark.parametrize("dtype,seed,n,w,h", [
    (torch.float64, 0, 300, 48, 40),     # non-multiple-of-16 size, dense overlap
    (torch.float64, 1, 60, 37, 23),
    (torch.float32, 2, 400, 64, 48),
])
def test_cpu_matches_torch(dtype, seed, n, w, h):
    scene = random_scene(n, w, h, seed=seed, dtype=dtype, focal=float(w), px_sigma=(0.6, 4.0),
                         opacity_range=(0.05, 0.99))
    tv, tg, tr = _run("torch", scene, w, h, 0.3)
    cv, cg, cr = _run("cpu", scene, w, h, 0.3)
    assert torch.equal(tr, cr) and (tr > 0).sum() > n // 2
    # float64: kernels are exact to rounding; float32: cpu composites in float64, torch in float32
    rtol, atol = (1e-9, 1e-11) if dtype == torch.float64 else (1e-4, 2e-5)
    for a, b in zip(tv, cv):
        torch.testing.assert_close(b, a, rtol=rtol, atol=atol)
    for k, (a, b) in enumerate(zip(tg, cg)):
        scale = a.abs().max().item()
        torch.testing.assert_close(b, a, rtol=rtol, atol=atol * max(1.0, scale), msg=f"grad {k}")
    assert tv[2].max() > 0.5 and (tv[2] == 0).sum() < tv[2].numel()


def test_cpu_saturated_pixels_terminate_like_torch():
    """Many opaque layers: transmittance falls below 1e-4, exercising early termination."""
    scene = random_scene(800, 32, 32, seed=4, dtype=torch.float64, focal=32.0, px_sigma=(2.0, 5.0),
                         opacity_range=(0.9, 1.0))
    tv, tg, _ = _run("torch", scene, 32, 32, 0.0)
    cv, cg, _ = _run("cpu", scene, 32, 32, 0.0)
    assert ((1 - tv[2]) < 2e-4).float().mean() > 0.5
    for a, b in zip(tv + tg, cv + cg):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-9)


def test_cpu_empty_and_culled():
    e = torch.zeros((0, 3), requires_grad=True)
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    out = rasterize(e, torch.zeros((0, 4)), torch.zeros((0, 3)), torch.zeros(0), torch.zeros(0),
                    np.eye(4), K, 32, 24, backend="cpu", bg=0.5)
    assert torch.all(out.gray == 0.5) and torch.all(out.depth == 0)
    m = torch.tensor([[0.0, 0, -2.0]], requires_grad=True)        # behind the camera
    out = rasterize(m, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1), torch.tensor([0.9]),
                    torch.tensor([1.0]), np.eye(4), K, 32, 24, backend="cpu")
    out.gray.sum().backward()
    assert out.radii.item() == 0 and torch.all(out.alpha == 0)
    assert torch.all(m.grad == 0) and torch.all(out.absgrad() == 0)


def test_numba_cache_dir_fallback(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert choose_cache_dir(tmp_path) is None                     # writable: numba's default
    blocker = tmp_path / "file"
    blocker.write_text("x")                                       # a file where a folder must go
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    got = choose_cache_dir(blocker / "pkg")
    assert got == str(tmp_path / "xdg" / "tomgs" / "numba")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "explicit"))
    assert choose_cache_dir(blocker / "pkg") == str(tmp_path / "explicit")


def test_numba_projection_vjp_matches_torch_autograd():
    """Hand-written projection gradients vs torch autograd, incl. Gaussians beyond the FoV clamp."""
    from tomgs_recon.mapping.raster import RasterConfig, project_gaussians
    from tomgs_recon.mapping.raster_cpu_project import project_gaussians_cpu
    w, h = 40, 30
    sc = random_scene(50, w, h, seed=9, dtype=torch.float64, focal=40.0)
    far = torch.tensor([[3.0, 0.2, 2.0], [-2.5, -1.9, 2.0], [0.1, 2.2, 1.5]], dtype=torch.float64)
    means = torch.cat([sc[0], far])                           # x/z = 1.5, -1.25; y/z = 1.47: clamped
    quats = torch.cat([sc[1], torch.randn(3, 4, dtype=torch.float64)])
    scales = torch.cat([sc[2], torch.full((3, 3), 1.5, dtype=torch.float64)])
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    cfg = RasterConfig()
    res = []
    for fn in (project_gaussians, project_gaussians_cpu):
        ins = [x.clone().requires_grad_(True) for x in (means, quats, scales)]
        p = fn(*ins, T, sc[6], w, h, cfg)
        g = torch.Generator().manual_seed(3)
        wm, wc, wz = (torch.randn(p.means2d.shape, generator=g, dtype=torch.float64),
                      torch.randn(p.conics.shape, generator=g, dtype=torch.float64),
                      torch.randn(p.depths.shape, generator=g, dtype=torch.float64))
        v = p.valid[:, None].double()
        ((p.means2d * wm * v).sum() + (p.conics * wc * v).sum() + (p.depths * wz * v[:, 0]).sum()).backward()
        res.append((p, [x.grad for x in ins]))
    (pt, gt), (pc, gc) = res
    assert torch.equal(pt.valid, pc.valid) and pt.valid[-3:].all()
    assert torch.equal(pt.radius_xy, pc.radius_xy)
    v = pt.valid
    for a, b in ((pt.means2d, pc.means2d), (pt.conics, pc.conics), (pt.depths, pc.depths)):
        torch.testing.assert_close(b[v], a[v], rtol=1e-10, atol=1e-12)
    for a, b in zip(gt, gc):
        torch.testing.assert_close(b, a, rtol=1e-8, atol=1e-10)


def test_exp_neg_matches_exp_on_the_compositing_range():
    """The kernels' polynomial exp(-s) is within 1e-12 (relative) of exp on [0, 5.6] (alpha >=
    1/255 needs s <= ln(0.99 * 255) = 5.53), so it cannot move a skip decision or a gradient."""
    from numba import njit

    from tomgs_recon.mapping import raster_cpu_kernels as kern

    @njit
    def ev(s):
        out = np.empty_like(s)
        for i in range(s.size):
            out[i] = kern.exp_neg(s[i])
        return out

    s = np.linspace(0.0, 5.6, 200_001)
    assert np.max(np.abs(ev(s) / np.exp(-s) - 1.0)) < 1e-12


def test_stable_depth_order_equals_a_stable_argsort_with_ties():
    from tomgs_recon.mapping import raster_cpu_kernels as kern
    rng = np.random.default_rng(0)
    z = rng.integers(0, 40, 3000).astype(np.float64) * 0.25 + 2.0     # many equal depths
    vis = np.flatnonzero(rng.random(3000) < 0.8)
    got = kern.stable_depth_order(vis, z)
    assert np.array_equal(got, vis[np.argsort(z[vis], kind="stable")])
    assert not np.array_equal(vis[np.argsort(z[vis])], got)   # the quicksort alone is not stable


def _composite_with_extents(scene, w, h, opacity_aware):
    """Forward + backward kernels on tile lists binned by opacity-aware or radius-box extents."""
    from tomgs_recon.mapping import raster_cpu_kernels as kern
    from tomgs_recon.mapping.raster import RasterConfig, tile_grid
    from tomgs_recon.mapping.raster_cpu_project import project_gaussians_cpu
    cfg = RasterConfig()
    p = project_gaussians_cpu(*scene[:3], scene[5], scene[6], w, h, cfg)
    m2, con, z = (x.detach().double().numpy() for x in (p.means2d, p.conics, p.depths))
    rxy = p.radius_xy.numpy()
    P, ext = kern.pack_gaussians(m2, con, scene[3].double().numpy(), scene[4].double().numpy(), z,
                                 rxy, cfg.alpha_min)
    if not opacity_aware:
        ext = np.where(rxy > 0, rxy, -1).astype(np.float64)
    ntx, nty = tile_grid(w, h, cfg.tile_size)
    order = kern.stable_depth_order(np.flatnonzero(p.valid.numpy()), z)
    offsets, entries = kern.bin_gaussians(m2[:, 0], m2[:, 1], ext[:, 0], ext[:, 1], order,
                                          cfg.tile_size, ntx, nty)
    prm = kern.gather_entries(entries, P)
    outs = [np.empty((h, w)) for _ in range(3)] + [np.empty((h, w), np.int64)]
    tiles = np.arange(ntx * nty, dtype=np.int64)
    kern.forward_tiles(offsets, prm, w, h, cfg.tile_size, ntx, tiles, cfg.alpha_max, cfg.alpha_min,
                       cfg.t_min, *outs)
    rng = np.random.default_rng(1)
    g = np.empty((entries.shape[0], 10))
    kern.backward_tiles(offsets, prm, w, h, cfg.tile_size, ntx, tiles, cfg.alpha_max, cfg.alpha_min,
                        outs[2], outs[3], *(rng.standard_normal((h, w)) for _ in range(3)), g)
    return outs[:3], kern.reduce_entries(entries, g, P.shape[0]), entries.shape[0]


def test_opacity_aware_tiles_give_the_radius_box_image_from_shorter_lists():
    """Binning by the ellipse alpha >= 1/255 instead of the 3.33-sigma radius only drops entries
    that composite nowhere: images and per-Gaussian gradients are bit-identical."""
    scene = random_scene(3000, 96, 80, seed=5, dtype=torch.float64, px_sigma=(0.5, 6.0),
                         opacity_range=(0.002, 0.99))
    img_r, grad_r, n_r = _composite_with_extents(scene, 96, 80, opacity_aware=False)
    img_o, grad_o, n_o = _composite_with_extents(scene, 96, 80, opacity_aware=True)
    assert n_o < 0.9 * n_r
    for a, b in zip(img_r, img_o):
        assert np.array_equal(a, b)
    assert np.array_equal(grad_r, grad_o) and np.abs(grad_r).max() > 0


def test_gaussians_below_alpha_min_get_zero_gradient():
    """o < 1/255 never composites: its gradients are exactly zero (and finite) in both backends."""
    scene = list(random_scene(200, 40, 32, seed=6, dtype=torch.float64, px_sigma=(1.0, 3.0)))
    scene[3] = scene[3].clone()
    scene[3][::3] = 0.002
    for backend in ("torch", "cpu"):
        _, grads, _ = _run(backend, scene, 40, 32, 0.2)
        for gr in grads:
            assert torch.isfinite(gr).all()
            assert torch.all(gr[::3] == 0)


def test_stored_contribution_backward_equals_the_recomputing_backward():
    """The backward over the forward's recorded contributions gives bit-identical gradients to the
    backward that recomputes footprints and exp, and the stream fits its capacity bound."""
    from tomgs_recon.mapping import raster_cpu_kernels as kern
    from tomgs_recon.mapping.raster import RasterConfig, tile_grid
    from tomgs_recon.mapping.raster_cpu_project import project_gaussians_cpu
    w, h = 96, 80
    scene = random_scene(3000, w, h, seed=7, dtype=torch.float64, px_sigma=(0.5, 6.0),
                         opacity_range=(0.002, 0.99))
    cfg = RasterConfig()
    p = project_gaussians_cpu(*scene[:3], scene[5], scene[6], w, h, cfg)
    m2, con, z = (x.detach().double().numpy() for x in (p.means2d, p.conics, p.depths))
    P, ext = kern.pack_gaussians(m2, con, scene[3].double().numpy(), scene[4].double().numpy(), z,
                                 p.radius_xy.numpy(), cfg.alpha_min)
    ntx, nty = tile_grid(w, h, cfg.tile_size)
    order = kern.stable_depth_order(np.flatnonzero(p.valid.numpy()), z)
    offsets, entries = kern.bin_gaussians(m2[:, 0], m2[:, 1], ext[:, 0], ext[:, 1], order,
                                          cfg.tile_size, ntx, nty)
    prm = kern.gather_entries(entries, P)
    tiles = np.arange(ntx * nty, dtype=np.int64)
    args = (offsets, prm, w, h, cfg.tile_size, ntx, tiles, cfg.alpha_max)
    plain = [np.empty((h, w)) for _ in range(3)] + [np.empty((h, w), np.int64)]
    kern.forward_tiles(*args, cfg.alpha_min, cfg.t_min, *plain)
    cap = kern.contribution_capacity(offsets, prm, w, h, cfg.tile_size, ntx)
    pix, val = np.full(cap[-1], 65535, np.uint16), np.full(cap[-1], np.nan)
    stored = [np.empty((h, w)) for _ in range(3)] + [np.empty((h, w), np.int64)]
    cstart, ccount = kern.forward_tiles_store(*args, cfg.alpha_min, cfg.t_min, *stored, cap, pix, val)
    for a, b in zip(plain, stored):
        assert np.array_equal(a, b)
    tile_of = np.searchsorted(offsets, np.arange(entries.shape[0]), side="right") - 1
    assert np.all(cstart >= cap[tile_of]) and np.all(cstart + ccount <= cap[tile_of + 1])
    used = np.concatenate([np.arange(s, s + c) for s, c in zip(cstart, ccount)])
    assert used.size == np.unique(used).size and np.all(pix[used] < 256) and np.isfinite(val[used]).all()
    assert 0 < ccount.sum() < cap[-1]
    rng = np.random.default_rng(2)
    vs = [rng.standard_normal((h, w)) for _ in range(3)]
    g_re = np.empty((entries.shape[0], 10))
    g_st = np.full((entries.shape[0], 10), np.nan)
    kern.backward_tiles(*args, cfg.alpha_min, plain[2], plain[3], *vs, g_re)
    kern.backward_stored(*args, stored[2], *vs, cstart, ccount, pix, val, g_st)
    assert np.array_equal(g_re, g_st) and np.abs(g_re).max() > 0



@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_stream_limit_falls_back_to_the_recomputing_backward(monkeypatch, dtype):
    """A render whose contribution stream would exceed ``STREAM_MAX_BYTES`` takes the recomputing
    backward; images are bit-identical either way, and so are the gradients of float64 renders
    (float32 renders store exp(-sigma) in float32: equal to float32 rounding)."""
    from tomgs_recon.mapping import raster_cpu
    calls = []
    for name in ("backward_tiles", "backward_stored"):
        f = getattr(raster_cpu.kern, name)
        monkeypatch.setattr(raster_cpu.kern, name,
                            lambda *a, _f=f, _n=name: (calls.append(_n), _f(*a))[1])
    scene = random_scene(400, 64, 48, seed=3, dtype=dtype, px_sigma=(0.6, 4.0),
                         opacity_range=(0.05, 0.99))
    sv, sg, _ = _run("cpu", scene, 64, 48, 0.2)
    monkeypatch.setattr(raster_cpu, "STREAM_MAX_BYTES", 0)
    fv, fg, _ = _run("cpu", scene, 64, 48, 0.2)
    assert calls == ["backward_stored", "backward_tiles"]
    for a, b in zip(sv, fv):
        assert torch.equal(a, b)
    for a, b in zip(sg, fg):
        if dtype == torch.float64:
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * a.abs().max().item())
    assert sg[0].abs().max() > 0
