"""DSO layer: eq. (4) recovers a known scale/shift, eq. (3) pulls inconsistent pixels to the
aligned prior, multi-view consistency flags corrupted depth."""
import torch

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.dso import DSOConfig, align_scale_shift, dso_step, multiview_consistency
from tomgs_recon.tracking.projective import projective_transform

torch.manual_seed(3)
H, W = 12, 16
INTR = torch.tensor([14.0, 14.0, 7.5, 5.5], dtype=torch.float64)


def _scene(K=6):
    xi = torch.zeros(K, 6, dtype=torch.float64)
    xi[:, 0] = torch.linspace(0, 0.25, K)
    poses = se3_exp(xi)
    # tilted world plane z = 2 + 0.3 x seen by cameras translated along x: consistent disparities
    rx = (torch.arange(W, dtype=torch.float64) - INTR[2]) / INTR[0]
    tx = poses[:, 0, 3]
    disps = ((1 - 0.3 * rx)[None, None, :] / (2 - 0.3 * tx)[:, None, None]).expand(K, H, W).clone()
    return poses, disps


def test_align_scale_shift_recovers_known_affine():
    d = 0.2 + torch.rand(3, H, W, dtype=torch.float64)
    theta = torch.tensor([0.5, 2.0, 1.3], dtype=torch.float64)
    gamma = torch.tensor([0.1, -0.3, 0.0], dtype=torch.float64)
    prior = (d - gamma[:, None, None]) / theta[:, None, None]
    valid = torch.ones_like(d, dtype=torch.bool)
    # corrupt a third of the pixels and exclude them from the fit (the "high-error" class)
    valid[:, :4] = False
    prior[:, :4] = 5.0
    th, ga, rel, bad = align_scale_shift(prior, d, valid)
    assert torch.allclose(th, theta, atol=1e-9) and torch.allclose(ga, gamma, atol=1e-9)
    assert not bool(bad.any()) and float(rel.max()) < 1e-9
    # wrong sign or too few valid pixels => bad frame
    _, _, _, bad2 = align_scale_shift(-prior, d, valid)
    assert bool(bad2.all())
    few = torch.zeros_like(valid)
    few[:, :2, :2] = True
    assert bool(align_scale_shift(prior, d, few)[3].all())


def test_multiview_consistency_flags_corrupted_depth():
    poses, disps = _scene()
    cons = multiview_consistency(poses, disps, INTR, eta=0.03, visible_num=2, neighbours=3)
    assert float(cons.double().mean()) > 0.6
    bad = disps.clone()
    bad[2, 4:8, 4:10] = 1.5          # z = 0.67 instead of 2
    c2 = multiview_consistency(poses, bad, INTR, eta=0.03, visible_num=2, neighbours=3)
    assert not bool(c2[2, 4:8, 4:10].any())
    assert float(c2[2, :, 12:].double().mean()) > 0.5


def test_dso_step_fuses_prior_into_inconsistent_pixels():
    poses, disps = _scene()
    K = disps.shape[0]
    ii = torch.tensor([k for k in range(K) for j in range(K) if 0 < abs(k - j) <= 2])
    jj = torch.tensor([j for k in range(K) for j in range(K) if 0 < abs(k - j) <= 2])
    target, _ = projective_transform(poses, disps, INTR, ii, jj)
    weight = torch.ones_like(target)
    weight[ii == 2] = 0.0          # frame 2's flow carries no information
    theta_true, gamma_true = 2.0, 0.1
    prior = (disps - gamma_true) / theta_true
    start = disps.clone()
    start[2] = 0.9                 # frame 2's disparity is wrong
    cons = multiview_consistency(poses, start, INTR)
    assert not bool(cons[2].any())
    th, ga, _, bad = align_scale_shift(prior, start, cons)
    th[2], ga[2] = 1.0, 0.0        # frame 2 has no consistent pixels to fit: start from identity
    active = torch.ones(K, dtype=torch.bool)
    cfg = DSOConfig()
    d = start
    for _ in range(40):
        d, th, ga = dso_step(poses, d, INTR, target, weight, ii, jj, prior, th, ga, cons, active, cfg,
                             ep=1e-6, lm=0.0, eta=1e-6)
    # other frames define theta, gamma; frame 2 follows its prior: theta2 * prior + gamma2 ~ d
    assert torch.allclose(th[[0, 1, 3, 4, 5]], torch.full((5,), theta_true, dtype=torch.float64), atol=1e-3)
    fit = th[2] * prior[2] + ga[2]
    assert torch.allclose(d[2], fit, atol=1e-3)
    assert float((d[0] - disps[0]).abs().max()) < 1e-3
