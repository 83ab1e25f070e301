"""gsplat backend: clear error without CUDA; on a GPU, same outputs/gradients as the cpu backend."""
import importlib.util

import numpy as np
import pytest
import torch

from tomgs_recon.errors import InputError
from tomgs_recon.mapping.raster import rasterize, random_scene, resolve_backend

HAS_GSPLAT = torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA error path")
def test_gsplat_without_cuda_raises_clear_error():
    sc = random_scene(5, 32, 24, seed=0)
    with pytest.raises(InputError, match="CUDA"):
        rasterize(*sc, 32, 24, backend="gsplat")
    assert resolve_backend("auto", "cpu") == "cpu"


@pytest.mark.skipif(not HAS_GSPLAT, reason="needs CUDA and gsplat")
def test_gsplat_matches_cpu_backend():
    w, h = 96, 64
    sc = random_scene(2000, w, h, seed=1, focal=float(w))
    res = {}
    for backend, dev in (("cpu", "cpu"), ("gsplat", "cuda")):
        ins = [x.to(dev).clone().requires_grad_(True) for x in sc[:5]]
        out = rasterize(*ins, sc[5].to(dev), sc[6].to(dev), w, h, backend=backend, bg=0.2)
        g = torch.Generator().manual_seed(0)
        wts = [torch.randn(h, w, generator=g).to(dev) for _ in range(3)]
        ((out.gray * wts[0]).sum() + (out.depth * wts[1]).sum() + (out.alpha * wts[2]).sum()).backward()
        res[backend] = [t.detach().cpu() for t in (out.gray, out.depth, out.alpha, out.means2d,
                                                    out.means2d.grad, out.absgrad(), *[x.grad for x in ins])]
        res[backend + "_radii"] = out.radii.cpu()
    assert (res["cpu_radii"] > 0).equal(res["gsplat_radii"] > 0)
    names = ["gray", "depth", "alpha", "means2d", "means2d.grad", "absgrad", "d_means", "d_quats",
             "d_scales", "d_opac", "d_gray"]
    for name, a, b in zip(names, res["cpu"], res["gsplat"]):
        scale = max(1.0, a.abs().max().item())
        np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=2e-3, atol=2e-4 * scale, err_msg=name)
