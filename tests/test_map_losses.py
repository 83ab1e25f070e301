"""Mapping losses: eq. (11) composition, SSIM properties and reference values, isotropic term."""
import numpy as np
import pytest
import torch

from tomgs_recon.mapping.losses import LossWeights, isotropic_loss, mapping_loss, ssim, ssim_map


def test_ssim_identity_and_gradients():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(40, 48, generator=g)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    b = (a + 0.1 * torch.randn(40, 48, generator=g)).clamp(0, 1).requires_grad_()
    s = ssim(b, a)
    assert 0.0 < float(s) < 0.99
    s.backward()
    assert torch.isfinite(b.grad).all() and b.grad.abs().sum() > 0


def test_ssim_matches_numpy_formula_on_constant_images():
    # constant images x=c1, y=c2: interior SSIM = (2 c1 c2 + C1) / (c1^2 + c2^2 + C1) (zero variance)
    x = torch.full((32, 32), 0.3)
    y = torch.full((32, 32), 0.6)
    m = ssim_map(x, y)
    c1 = 0.01 ** 2
    expect = (2 * 0.3 * 0.6 + c1) / (0.3 ** 2 + 0.6 ** 2 + c1)
    assert float(m[16, 16]) == pytest.approx(expect, rel=2e-4)


def test_ssim_agrees_with_evaluation_module():
    ev = pytest.importorskip("tomgs_recon.evaluation.image_metrics")
    rng = np.random.default_rng(1)
    a = rng.uniform(size=(30, 40))
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    assert float(ssim(torch.tensor(a), torch.tensor(b))) == pytest.approx(ev.ssim(a, b), abs=2e-3)


def test_mapping_loss_eq11_weights():
    img = torch.zeros(20, 20)
    ren = torch.full((20, 20), 0.1)
    d_gt = torch.full((20, 20), 2.0)
    d_r = torch.full((20, 20), 2.5)
    valid = torch.zeros(20, 20, dtype=torch.bool)
    valid[:, :10] = True
    d_r[:, 10:] = 100.0                           # invalid pixels must not count
    loss, parts = mapping_loss(ren, d_r, img, d_gt, valid, LossWeights())
    s = float(ssim(ren, img))
    expect = 0.8 * 0.1 + 0.2 * (1 - s) + 0.2 * 0.5
    assert float(loss) == pytest.approx(expect, rel=1e-5)
    assert parts["depth_l1"] == pytest.approx(0.5)
    loss0, _ = mapping_loss(ren, d_r, img, d_gt, torch.zeros_like(valid), LossWeights())
    assert float(loss0) == pytest.approx(0.8 * 0.1 + 0.2 * (1 - s), rel=1e-5)


def test_isotropic_loss():
    iso = torch.log(torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]]))
    assert float(isotropic_loss(iso)) == pytest.approx(0.0, abs=1e-7)
    an = torch.log(torch.tensor([[0.1, 0.1, 0.4]]))   # mean 0.2 -> |dev| = 0.1, 0.1, 0.2
    assert float(isotropic_loss(an)) == pytest.approx(0.4 / 3, rel=1e-5)


def test_static_mask_excludes_pixels_from_photometric_terms():
    import torch

    from tomgs_recon.mapping.losses import LossWeights, mapping_loss

    g = torch.rand(32, 40)
    r = g.clone()
    r[:, :10] = 1.0 - r[:, :10]                        # large error only in the masked-out band
    mask = torch.ones(32, 40, dtype=torch.bool)
    mask[:, :10] = False
    z = torch.zeros(32, 40)
    w = LossWeights(lambda_depth=0.0)
    full, _ = mapping_loss(r, z, g, z, mask, w)
    masked, parts = mapping_loss(r, z, g, z, mask, w, pixel_mask=mask)
    assert full > 0.05 and masked < 0.2 * full    # (SSIM windows still straddle the band edge)
    assert parts["l1"] < 1e-7


def test_cpu_blur_matches_convolution_and_its_gradient_is_exact(monkeypatch):
    """The OpenCV blur behind SSIM on CPU equals the grouped-convolution blur, and its hand-written
    backward (the same blur: zero padding, symmetric window) passes gradcheck."""
    import torch.nn.functional as F

    from tomgs_recon.mapping.losses import _blur, _gauss_1d

    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 5, 23, 31, generator=g, dtype=torch.float64)
    w = _gauss_1d(11, 1.5).to(torch.float64)
    ref = F.conv2d(x, w.view(1, 1, 1, 11).expand(5, 1, 1, 11), padding=(0, 5), groups=5)
    ref = F.conv2d(ref, w.view(1, 1, 11, 1).expand(5, 1, 11, 1), padding=(5, 0), groups=5)
    assert torch.allclose(_blur(x, 11, 1.5), ref, atol=1e-12)
    xs = x[:1, :2, :9, :12].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: _blur(t, 11, 1.5), (xs,), eps=1e-6, atol=1e-8)
    # SSIM's gradient through the OpenCV blur equals the one through torch's convolution
    import tomgs_recon.mapping.losses as L

    def conv_blur(t, size, sigma):
        c = t.shape[1]
        k = _gauss_1d(size, sigma).to(t.dtype)
        t = F.conv2d(t, k.view(1, 1, 1, size).expand(c, 1, 1, size), padding=(0, size // 2), groups=c)
        return F.conv2d(t, k.view(1, 1, size, 1).expand(c, 1, size, 1), padding=(size // 2, 0), groups=c)

    a = torch.rand(40, 48, generator=g)
    b = torch.rand(40, 48, generator=g)
    grads = []
    for blur in (L._blur, conv_blur):
        monkeypatch.setattr(L, "_blur", blur)
        t = a.clone().requires_grad_(True)
        ssim(t, b).backward()
        grads.append(t.grad)
    assert torch.allclose(grads[0], grads[1], rtol=1e-4, atol=1e-7)


def test_cpu_ssim_with_its_written_out_gradient_equals_the_autograd_one():
    """The CPU SSIM (moments on OpenCV, gradient by hand) gives torch autograd's SSIM and gradient
    through the same blur, also under a pixel mask, and passes gradcheck in float64."""
    import tomgs_recon.mapping.losses as L

    g = torch.Generator().manual_seed(5)
    a = torch.rand(2, 37, 45, generator=g)
    b = (a + 0.2 * torch.randn(2, 37, 45, generator=g)).clamp(0, 1)
    w = torch.rand(2, 37, 45, generator=g)             # any incoming gradient, e.g. a mask / n
    fast = a.clone().requires_grad_(True)
    ref = a.clone().requires_grad_(True)
    s_fast = ssim_map(fast, b)
    s_ref = ssim_map(ref, b.clone().requires_grad_(True))   # a target with grad takes the autograd path
    assert torch.allclose(s_fast, s_ref.detach(), atol=1e-6)
    (s_fast * w).sum().backward()
    (s_ref * w).sum().backward()
    assert torch.allclose(fast.grad, ref.grad, rtol=1e-4, atol=1e-6)
    x = torch.rand(1, 9, 12, dtype=torch.float64, generator=g).requires_grad_(True)
    y = torch.rand(1, 9, 12, dtype=torch.float64, generator=g)
    k = L._gauss_1d(11, 1.5).numpy().astype(np.float64)
    assert torch.autograd.gradcheck(lambda t: L._SSIMCPU.apply(t, y, k), (x,), eps=1e-6, atol=1e-7)
