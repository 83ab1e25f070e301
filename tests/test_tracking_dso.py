"""DSO layer: eq. (4) recovers a known scale/shift, eq. (3) pulls inconsistent pixels to the
aligned prior, multi-view consistency flags corrupted depth."""
import torch

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.ba import BAOptions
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
                             BAOptions(ep=1e-6, lm=0.0, robust_delta=None), eta=1e-6)
    # other frames define theta, gamma; frame 2 follows its prior: theta2 * prior + gamma2 ~ d
    assert torch.allclose(th[[0, 1, 3, 4, 5]], torch.full((5,), theta_true, dtype=torch.float64), atol=1e-3)
    fit = th[2] * prior[2] + ga[2]
    assert torch.allclose(d[2], fit, atol=1e-3)
    assert float((d[0] - disps[0]).abs().max()) < 1e-3


def test_robust_fit_ignores_pixels_where_the_prior_is_wrong():
    """A tenth of the valid pixels carry a prior 50 % off: the plain fit is pulled away, the
    Cauchy-reweighted fit (DSOConfig.fit_iters) recovers theta and gamma; the paper's bad-frame
    residual still sees every valid pixel."""
    g = torch.Generator().manual_seed(0)
    d = 0.2 + torch.rand(2, H, W, dtype=torch.float64, generator=g)
    theta = torch.tensor([0.5, 2.0], dtype=torch.float64)
    gamma = torch.tensor([0.1, -0.3], dtype=torch.float64)
    prior = (d - gamma[:, None, None]) / theta[:, None, None]
    wrong = torch.rand(2, H, W, generator=g) < 0.1
    prior = torch.where(wrong, prior * 1.5, prior)
    valid = torch.ones_like(d, dtype=torch.bool)
    th0, ga0, rel0, _ = align_scale_shift(prior, d, valid, mono_thres=1.0)
    th, ga, rel, _ = align_scale_shift(prior, d, valid, mono_thres=1.0, iters=DSOConfig().fit_iters)
    assert float((th0 - theta).abs().max()) > 0.05
    assert torch.allclose(th, theta, rtol=1e-3) and torch.allclose(ga, gamma, atol=1e-3)
    assert float(rel.min()) > 0.02            # the wrong pixels still count in the bad-frame test


def test_prior_weights_follow_the_fit_and_the_pixel_disagreement():
    """Keyframe weight falls with the fit spread; on consistent pixels the weight falls where the
    aligned prior disagrees with the tracked disparity; inconsistent pixels keep the keyframe's."""
    from tomgs_recon.tracking.dso import fit_spread, keyframe_weight, prior_weights
    cfg = DSOConfig()
    g = torch.Generator().manual_seed(1)
    d = 0.5 + torch.rand(2, H, W, dtype=torch.float64, generator=g)
    noise = torch.tensor([0.01, 0.2], dtype=torch.float64)[:, None, None]
    prior = d * (1 + noise * torch.randn(2, H, W, dtype=torch.float64, generator=g))
    prior[0, :3, :3] *= 1.5                    # a patch where frame 0's prior is wrong
    cons = torch.ones_like(d, dtype=torch.bool)
    cons[0, 6:, :] = False
    th, ga = torch.ones(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    spread = fit_spread(prior, d, cons, th, ga)
    assert 0.005 < float(spread[0]) < 0.03 and float(spread[1]) > 0.1
    kw = keyframe_weight(spread, cfg)
    assert float(kw[0]) > 0.7 and float(kw[1]) < cfg.min_keyframe_weight * 3
    pw = prior_weights(prior, d, th, ga, cons, spread, kw, cfg)
    assert float(pw[0, :3, :3].max()) < 0.05 * float(kw[0])       # the wrong patch
    assert float(pw[0, 3:6, 4:].median()) > 0.8 * float(kw[0])     # the rest of the consistent pixels
    assert torch.allclose(pw[0, 6:], torch.full_like(pw[0, 6:], float(kw[0])))  # inconsistent: keyframe weight


def test_a_prior_that_fits_nowhere_turns_the_layer_off_and_costs_nothing():
    """Depth passed where disparity is expected (the affine fit's scale comes out negative on
    every keyframe): the layer switches itself off for the sequence and the ATE is that of the
    run without a prior (the paper's layer alone: 1.28x, project measurement)."""
    import numpy as np

    from tomgs_recon.evaluation.ate import ate
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence
    from tomgs_recon.tracking.tracking_image import tracking_images
    s = simulate_sequence(SimConfig(frames=48, width=160, height=128, motion="aggressive", seed=1))
    imgs = tracking_images(list(s.raw))

    cfg = TrackerConfig()
    cfg.dso = DSOConfig(depth_only=False)     # the layer in the pose updates (depth-only cannot move them)

    def run(prior):
        r = track_sequence(imgs, s.camera, s.timestamps, s.frozen, prior, None, cfg)
        return ate(camera_to_world(r.T_cw)[:, :3, 3], s.T_wc[:, :3, 3]).rmse

    base = run(None)
    wrong = run(1.0 / np.maximum(s.prior_disp, 1e-3))
    assert wrong <= 1.05 * base, (wrong, base)


def test_corrupt_prior_adds_what_it_says():
    import numpy as np

    from tomgs_recon.simulate.sensor import corrupt_prior
    p = np.random.default_rng(0).uniform(0.5, 1.5, (3, 32, 40)).astype(np.float32)
    assert np.allclose(corrupt_prior(p), p)
    shifted = corrupt_prior(p, shift=-0.4)
    assert np.allclose(p - shifted, 0.4 * np.median(p, axis=(1, 2))[:, None, None], atol=1e-5)
    noisy = corrupt_prior(p, noise=0.15)
    assert abs(float((noisy - p).std(axis=(1, 2)).mean()) - 0.15 * float(np.median(p))) < 0.02
    biased = corrupt_prior(p, bias=0.3)
    ratio = biased / p
    assert 0.15 < float(ratio.std()) < 0.45 and (biased > 0).all()


def test_depth_only_layer_keeps_the_trajectory_and_lowers_the_keyframe_depth_error():
    """``DSOConfig.depth_only``: the prior refines the keyframe depths once the poses are final, so
    the trajectory is bit for bit the one without a prior while the depths get closer to the truth
    (160x128, 48 frames, aggressive seed 1: the size where the coupled layer raised ATE 1.31x)."""
    import numpy as np

    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, track_sequence
    from tomgs_recon.tracking.tracking_image import tracking_images
    s = simulate_sequence(SimConfig(frames=48, width=160, height=128, motion="aggressive", seed=1))
    imgs = tracking_images(list(s.raw))
    cfg = TrackerConfig()
    cfg.dso = DSOConfig(depth_only=True)

    def depth_error(r):
        errs = []
        for k, f in enumerate(r.keyframes):
            d, gt = r.kf_depth[k], s.depth[f]
            v = (d > 0) & (gt > 0)
            sc = np.median(gt[v] / d[v])
            errs.append(np.median(np.abs(sc * d[v] - gt[v]) / gt[v]))
        return float(np.median(errs))

    base = track_sequence(imgs, s.camera, s.timestamps, s.frozen, None, None, cfg)
    fused = track_sequence(imgs, s.camera, s.timestamps, s.frozen, s.prior_disp, None, cfg)
    assert fused.figures["dso_depth_steps"] == cfg.dso.refine_steps
    assert np.array_equal(fused.T_cw, base.T_cw)
    assert depth_error(fused) < 0.9 * depth_error(base), (depth_error(fused), depth_error(base))
