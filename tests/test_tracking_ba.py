"""Projective Jacobians vs finite differences; dense BA (eq. 2) recovers poses and depths of a
synthetic scene from exact-but-noisy correspondences; motion-only BA recovers a frame pose."""
import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.ba import BAOptions, dense_ba, motion_only_ba
from tomgs_recon.tracking.projective import projective_transform

torch.manual_seed(1)
H, W = 12, 16
INTR = torch.tensor([14.0, 14.0, 7.5, 5.5], dtype=torch.float64)


def _scene(K=5):
    xi = torch.zeros(K, 6, dtype=torch.float64)
    xi[:, 0] = torch.linspace(0, 0.4, K)          # sideways translation
    xi[:, 2] = torch.linspace(0, 0.15, K)
    xi[:, 4] = torch.linspace(0, 0.08, K)         # yaw
    poses = se3_exp(xi)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, H, dtype=torch.float64),
                            torch.linspace(-1, 1, W, dtype=torch.float64), indexing="ij")
    base = 1.0 / (2.0 + 0.6 * torch.sin(2 * xx) + 0.4 * yy)
    disps = torch.stack([base * (1 + 0.05 * k) for k in range(K)])
    ii, jj = torch.meshgrid(torch.arange(K), torch.arange(K), indexing="ij")
    m = ((ii - jj).abs() >= 1) & ((ii - jj).abs() <= 2)
    return poses, disps, ii[m], jj[m]


def test_projective_jacobians_match_finite_differences():
    poses, disps, ii, jj = _scene()
    _, _, Ji, Jj, Jz = projective_transform(poses, disps, INTR, ii, jj, jacobian=True)
    h = 1e-6
    for k in range(6):
        for which, J in (("i", Ji), ("j", Jj)):
            d = torch.zeros(6, dtype=torch.float64)
            d[k] = h
            out = []
            for sgn in (1, -1):
                P = poses.clone()
                idx = ii if which == "i" else jj
                # perturb each edge's frame separately: evaluate edge by edge through a copy
                res = []
                for e in range(ii.numel()):
                    Pe = poses.clone()
                    Pe[idx[e]] = se3_exp(sgn * d) @ Pe[idx[e]]
                    c, _ = projective_transform(Pe, disps, INTR, ii[e:e + 1], jj[e:e + 1])
                    res.append(c)
                out.append(torch.cat(res))
            num = (out[0] - out[1]) / (2 * h)
            assert torch.allclose(num, J[..., k], atol=1e-5), (which, k)
    dd = 1e-6
    c1, _ = projective_transform(poses, disps + dd, INTR, ii, jj)
    c0, _ = projective_transform(poses, disps - dd, INTR, ii, jj)
    assert torch.allclose((c1 - c0) / (2 * dd), Jz, atol=1e-5)


def test_dense_ba_recovers_poses_and_depths_from_noisy_correspondences():
    poses, disps, ii, jj = _scene()
    target, valid = projective_transform(poses, disps, INTR, ii, jj)
    assert bool(valid.all())
    target = target + 0.02 * torch.randn_like(target)
    weight = torch.ones_like(target)
    # two poses fixed => gauge (incl. scale) fixed, everything else is observable
    p0 = poses.clone()
    p0[2:] = se3_exp(0.03 * torch.randn(3, 6, dtype=torch.float64)) @ poses[2:]
    d0 = disps * (1 + 0.2 * torch.randn_like(disps)).clamp(0.6, 1.4)
    opts = BAOptions(ba_iters=12, lm=1e-4, ep=1e-3, robust_delta=None)
    P, D, info = dense_ba(p0, d0, INTR, target, weight, ii, jj, t0=2, t1=5, opts=opts, eta=1e-6)
    assert info.solved and info.rms_after < info.rms_before
    assert info.rms_after < 0.05
    terr = (P[:, :3, 3] - poses[:, :3, 3]).norm(dim=-1).max()
    assert terr < 5e-3, terr
    rel = ((D - disps).abs() / disps).median()
    assert rel < 0.01, rel
    # sparse solver path gives the same answer
    P2, D2, _ = dense_ba(p0, d0, INTR, target, weight, ii, jj, t0=2, t1=5,
                         opts=BAOptions(ba_iters=12, lm=1e-4, ep=1e-3, robust_delta=None, sparse_threshold=0),
                         eta=1e-6)
    assert torch.allclose(P, P2, atol=1e-8) and torch.allclose(D, D2, atol=1e-8)


def test_motion_only_ba_recovers_frame_pose():
    poses, disps, _, _ = _scene()
    true = se3_exp(torch.tensor([[0.2, 0.05, 0.1, 0.01, 0.04, 0.0]], dtype=torch.float64))
    allp = torch.cat([poses[:2], true])
    ii = torch.tensor([0, 1])
    jj = torch.tensor([2, 2])
    dd = torch.cat([disps[:2], torch.ones(1, H, W, dtype=torch.float64)])
    target, _ = projective_transform(allp, dd, INTR, ii, jj)
    init = se3_exp(torch.tensor([[0.15, 0.0, 0.05, 0.0, 0.0, 0.0]], dtype=torch.float64))
    out = motion_only_ba(poses[:2], disps[:2], init, INTR, target, torch.ones_like(target), ii,
                         torch.tensor([0, 0]), BAOptions(ba_iters=8, ep=1e-6, robust_delta=None))
    assert (out - true).abs().max() < 1e-6


def test_student_t_weights_reject_cells_that_move_on_their_own():
    """A block of cells displaced by a motion of its own (an object moving in view, 20 % of the
    cells): repeated updates with the Student-t rigidity weights recover the poses, Huber alone is
    pulled off by the block; inlier cells keep a weight close to 1."""
    from tomgs_recon.tracking.ba import student_t_weights
    torch.manual_seed(0)
    poses, disps, ii, jj = _scene()
    target, _ = projective_transform(poses, disps, INTR, ii, jj)
    target = target + 0.02 * torch.randn_like(target)
    block = torch.zeros(H, W, dtype=torch.bool)
    block[3:8, 5:11] = True                                # 30 of 192 cells
    target[:, block, 1] += 0.6 * (jj - ii).to(torch.float64)[:, None]   # moves down, off the epipolar lines
    weight = torch.ones_like(target)
    p0 = poses.clone()
    p0[2:] = se3_exp(0.01 * torch.randn(3, 6, dtype=torch.float64)) @ poses[2:]

    def run(dof):
        P, D = p0.clone(), disps.clone()
        opts = BAOptions(ba_iters=2, lm=1e-4, ep=1e-3, robust_delta=1.0, outlier_dof=dof)
        for _ in range(20):
            w = weight
            if dof:
                c, v = projective_transform(P, D, INTR, ii, jj)
                w = weight * student_t_weights(target - c, weight[..., 0] * v, dof, opts.outlier_min_scale)[..., None]
            P, D, _ = dense_ba(P, D, INTR, target, w, ii, jj, t0=2, t1=5, opts=opts, eta=1e-4)
        c, v = projective_transform(P, D, INTR, ii, jj)
        t = student_t_weights(target - c, weight[..., 0] * v, 5.0, opts.outlier_min_scale)
        return (P[:, :3, 3] - poses[:, :3, 3]).norm(dim=-1).max(), t

    err_huber, _ = run(0.0)
    err_t, t = run(5.0)
    assert err_t < 0.3 * err_huber, (err_t, err_huber)             # 0.054 vs 0.53 when written
    assert t[:, block].mean() < 0.4 and t[:, ~block].mean() > 0.9, (t[:, block].mean(), t[:, ~block].mean())


def test_block_sparse_system_equals_the_dense_one_on_a_band_graph():
    """Nine keyframes joined to their two neighbours each side: the reduced system has blocks only
    within four poses of each other, the block-sparse assembly keeps just those and gives the dense
    solve's poses and disparities."""
    from tomgs_recon.tracking.ba import block_pattern
    torch.manual_seed(3)
    poses, disps, ii, jj = _scene(K=9)
    target, _ = projective_transform(poses, disps, INTR, ii, jj)
    target = target + 0.02 * torch.randn_like(target)
    weight = torch.ones_like(target)
    p0 = poses.clone()
    p0[1:] = se3_exp(0.02 * torch.randn(8, 6, dtype=torch.float64)) @ poses[1:]
    d0 = disps * (1 + 0.1 * torch.randn_like(disps)).clamp(0.7, 1.3)
    o = dict(ba_iters=6, lm=1e-4, ep=1e-3, robust_delta=None)
    dense = dense_ba(p0, d0, INTR, target, weight, ii, jj, t0=1, t1=9, opts=BAOptions(**o), eta=1e-6)
    sparse = dense_ba(p0, d0, INTR, target, weight, ii, jj, t0=1, t1=9,
                      opts=BAOptions(**o, sparse_threshold=0), eta=1e-6)
    assert dense[2].solved and sparse[2].solved and dense[2].rms_after < dense[2].rms_before
    assert torch.allclose(dense[0], sparse[0], atol=1e-9) and torch.allclose(dense[1], sparse[1], atol=1e-9)
    order = torch.argsort(ii, stable=True)
    slot, blocks = block_pattern(ii[order].numpy(), jj[order].numpy(), 1, 8)
    assert len(blocks) < 8 * 8 and np.all(np.abs(blocks[:, 0] - blocks[:, 1]) <= 4)
    assert (slot >= 0).sum() == len(blocks) and slot[0, 7] == -1
