"""The numba kernels of the tracker against plain torch/numpy references: one dense-BA step equals
the damped Gauss-Newton step of the full (un-reduced) normal equations built from the torch
Jacobians of ``projective_transform``; the coordinates-only reprojection equals the torch path;
the flow pooling equals numpy's 8x8 reshape-sum (bit-identical with numpy 2.x's summation order,
which the tracker's results were checked against; compared here to float32 rounding)."""
import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.ba import BAOptions, dense_ba
from tomgs_recon.tracking.flow_operator import _pool, pool_to_grid
from tomgs_recon.tracking.projective import projective_transform

from test_tracking_ba import INTR, _scene


def _reference_step(poses, disps, target, weight, ii, jj, t0, t1, ep, eta, scale):
    """One Gauss-Newton step on all of eq. (2) at once (poses [t0, t1) and every disparity)."""
    K, h, w = disps.shape
    N, P = h * w, t1 - t0
    coords, valid, Ji, Jj, Jz = projective_transform(poses, disps, INTR, ii, jj, jacobian=True)
    r = torch.where(valid[..., None], target - coords, torch.zeros_like(coords)).reshape(-1)
    wt = (weight * valid[..., None] * scale).reshape(-1)
    E = ii.numel()
    J = torch.zeros(E, N, 2, 6 * P + K * N, dtype=torch.float64)
    for e in range(E):
        for p, Jp in ((int(ii[e]) - t0, Ji[e]), (int(jj[e]) - t0, Jj[e])):
            if 0 <= p < P:
                J[e, :, :, 6 * p:6 * p + 6] = Jp.reshape(N, 2, 6)
        cols = 6 * P + int(ii[e]) * N + torch.arange(N)
        J[e, torch.arange(N), :, cols] = Jz[e].reshape(N, 2)
    J = J.reshape(-1, 6 * P + K * N)
    A = J.T @ (wt[:, None] * J)
    b = J.T @ (wt * r)
    A[:6 * P, :6 * P] += ep * torch.eye(6 * P, dtype=torch.float64)
    A[6 * P:, 6 * P:] += eta * torch.eye(K * N, dtype=torch.float64)
    x = torch.linalg.solve(A, b)
    new = poses.clone()
    new[t0:t1] = se3_exp(x[:6 * P].reshape(P, 6)) @ poses[t0:t1]
    return new, disps + x[6 * P:].reshape(K, h, w)


def test_dense_ba_step_equals_full_normal_equations():
    poses, disps, ii, jj = _scene()
    target, _ = projective_transform(poses, disps, INTR, ii, jj)
    g = torch.Generator().manual_seed(3)
    target = target + 0.3 * torch.randn(target.shape, generator=g, dtype=torch.float64)
    weight = torch.rand(target.shape, generator=g, dtype=torch.float64)
    p0 = se3_exp(0.01 * torch.randn(poses.shape[0], 6, generator=g, dtype=torch.float64)) @ poses
    d0 = disps * (1 + 0.05 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    perm = torch.randperm(ii.numel(), generator=g)          # unsorted edges, as the graph passes them
    ii, jj, target, weight = ii[perm], jj[perm], target[perm], weight[perm]
    opts = BAOptions(ba_iters=1, lm=0.0, ep=0.1, weight_scale=1e-2, robust_delta=None)
    P1, D1, info = dense_ba(p0, d0, INTR, target, weight, ii, jj, t0=1, t1=4, opts=opts, eta=1e-3)
    P2, D2 = _reference_step(p0, d0, target, weight, ii, jj, 1, 4, 0.1, 1e-3, 1e-2)
    assert info.solved
    assert torch.allclose(P1, P2, atol=1e-10)
    assert torch.allclose(D1, D2.clamp_min(1e-3), atol=1e-10)


def test_fast_reprojection_matches_torch_path():
    poses, disps, ii, jj = _scene()
    c_fast, v_fast = projective_transform(poses, disps, INTR, ii, jj)
    c_ref, v_ref = projective_transform(poses, disps, INTR, ii, jj, jacobian=True)[:2]
    assert torch.equal(v_fast, v_ref)
    assert torch.allclose(c_fast, c_ref, atol=1e-10)


def test_flow_pooling_matches_numpy_reshape_sum():
    rng = np.random.default_rng(0)
    for H, W in ((64, 80), (70, 83)):
        h, w = H // 8, W // 8
        conf = (rng.random((H, W)) ** 3).astype(np.float32)
        flow = (rng.normal(size=(H, W, 2)) * 7).astype(np.float32)
        target, wgt = pool_to_grid(flow, conf, h, w)
        wsum = _pool(conf, h, w)
        fmean = _pool(flow * conf[..., None], h, w) / np.maximum(wsum, 1e-9)[..., None]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        assert np.allclose(wgt, (wsum / 64.0).astype(np.float32), rtol=1e-6, atol=1e-7)
        ref = (np.stack([xx, yy], -1) + fmean / 8.0).astype(np.float32)
        assert np.allclose(target, ref, rtol=1e-6, atol=1e-5)


def test_disparity_terms_equal_torch_jacobians_with_huber_weights():
    """The DSO layer's disparity normal equations (kernel path) equal the torch Jacobians."""
    from tomgs_recon.tracking.ba import disparity_terms, robust_weights
    poses, disps, ii, jj = _scene()
    target, _ = projective_transform(poses, disps, INTR, ii, jj)
    g = torch.Generator().manual_seed(5)
    target = target + 0.8 * torch.randn(target.shape, generator=g, dtype=torch.float64)
    weight = torch.rand(target.shape, generator=g, dtype=torch.float64)
    d0 = disps * (1 + 0.05 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    C, gz = disparity_terms(poses, d0, INTR, target, weight, ii, jj, weight_scale=1e-2, robust_delta=1.0)
    coords, valid, _, _, Jz = projective_transform(poses, d0, INTR, ii, jj, jacobian=True, jacobian_i=False)
    r = torch.where(valid[..., None], target - coords, torch.zeros_like(coords))
    wt = weight * valid[..., None] * 1e-2 * robust_weights(r, 1.0)[..., None]
    K, h, w = d0.shape
    C_ref = torch.zeros(K, h, w, dtype=torch.float64).index_add_(0, ii, (wt * Jz * Jz).sum(-1))
    g_ref = torch.zeros(K, h, w, dtype=torch.float64).index_add_(0, ii, (wt * Jz * r).sum(-1))
    assert float(C_ref.abs().max()) > 0 and (robust_weights(r, 1.0) < 1).any()
    assert torch.allclose(C, C_ref, rtol=1e-9, atol=1e-14)
    assert torch.allclose(gz, g_ref, rtol=1e-9, atol=1e-14)
