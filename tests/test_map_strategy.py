"""AbsGS densification / pruning, observation prune, cap and Adam-state surgery on constructed cases."""
import numpy as np
import pytest
import torch

from tomgs_recon.mapping.gaussians import GaussianModel
from tomgs_recon.mapping.strategy import AbsGSStrategy, StrategyConfig, make_optimizer

W = H = 100          # NDC factor (W/2, H/2) = 50
LRS = dict(means=1e-3, quats=1e-3, log_scales=1e-3, opacity_logits=1e-2, gray=1e-2)


def _model(scales, opac=0.5, kf=0):
    n = len(scales)
    xyz = np.stack([np.linspace(-1, 1, n), np.zeros(n), np.full(n, 3.0)], 1)
    return GaussianModel.from_points(xyz, np.full(n, 0.5), np.asarray(scales, float), opacity=opac, kf_id=kf)


def _acc(st, grad_px, abs_px, radii=None, views=2):
    n = len(grad_px)
    g = torch.tensor(np.stack([grad_px, np.zeros(n)], 1), dtype=torch.float32)
    a = torch.tensor(np.stack([abs_px, np.zeros(n)], 1), dtype=torch.float32)
    r = torch.full((n,), 5, dtype=torch.int32) if radii is None else torch.as_tensor(radii, dtype=torch.int32)
    for _ in range(views):
        st.accumulate(g, a, r, W, H)


def test_clone_uses_signed_grad_split_uses_abs_grad():
    # extent 1, percent_dense 0.01: scale 0.001 is small (clone side), 0.05 large (split side)
    scales = [0.001, 0.001, 0.05, 0.05]
    m = _model(scales)
    opt = make_optimizer(m, LRS)
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    hi, lo = 1e-5, 1e-6                      # px; ×50 -> 5e-4 (above both thresholds) / 5e-5 (below)
    _acc(st, grad_px=[hi, lo, hi, lo], abs_px=[lo, hi, lo, hi])
    info = st.densify_and_prune(m, opt, extent=1.0)
    # #0 cloned (signed high), #1 not (only abs high), #2 not split (abs low), #3 split into 2
    assert info["cloned"] == 1 and info["split"] == 1
    assert len(m) == 4 + 1 + 1
    s = m.scales.detach().amax(1)
    assert int((torch.isclose(s, torch.tensor(0.05 / 1.6), rtol=1e-4)).sum()) == 2
    assert int((torch.isclose(s, torch.tensor(0.001), rtol=1e-4)).sum()) == 3
    assert int((torch.isclose(s, torch.tensor(0.05), rtol=1e-4)).sum()) == 1
    # optimiser follows the model tensors
    assert [g["params"][0] is getattr(m, g["name"]) for g in opt.param_groups] == [True] * 5
    assert st.count.numel() == len(m) and float(st.count.sum()) == 0.0


def test_thresholds_are_in_ndc_units():
    m = _model([0.001])
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    _acc(st, grad_px=[0.00021 / 50], abs_px=[0.0])     # just above 0.0002 in NDC
    assert st.densify_and_prune(m, None, 1.0)["cloned"] == 1
    m = _model([0.001])
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    _acc(st, grad_px=[0.00019 / 50], abs_px=[0.0])
    assert st.densify_and_prune(m, None, 1.0)["cloned"] == 0


def test_invisible_views_do_not_count():
    m = _model([0.001, 0.001])
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    _acc(st, grad_px=[1e-5, 1e-5], abs_px=[0, 0], radii=[5, 0])
    assert float(st.count[1]) == 0 and float(st.count[0]) == 2
    assert st.densify_and_prune(m, None, 1.0)["cloned"] == 1


def test_prune_opacity_screen_and_world_size():
    m = _model([0.01, 0.01, 0.01, 0.2])              # #3 world scale 0.2 > 0.1 x extent 1
    with torch.no_grad():
        m.opacity_logits[1] = -4.0                     # sigmoid = 0.018 < 0.05
    st = AbsGSStrategy()
    _acc(st, [0, 0, 0, 0], [0, 0, 0, 0], radii=[5, 5, 25, 5])   # #2 screen radius 25 > 20
    info = st.densify_and_prune(m, None, extent=1.0)
    assert info["pruned"] == 3 and len(m) == 1
    assert float(m.opacities[0]) == pytest.approx(0.5)


def test_observation_prune_only_newest_keyframes():
    a, b = _model([0.01] * 3, kf=1), _model([0.01] * 3, kf=7)
    m = a.cat(b)
    st = AbsGSStrategy()
    n_obs = torch.tensor([0, 1, 5, 0, 2, 3])
    removed = st.prune_unobserved(m, None, n_obs, newest_kf_ids=[5, 6, 7])
    assert removed.tolist() == [False, False, False, True, True, False] and len(m) == 4  # kf 7, n_obs 0 / 2
    assert m.kf_id.tolist() == [1, 1, 1, 7]


def test_adam_state_kept_for_survivors_zero_for_new():
    m = _model([0.01] * 4)
    opt = make_optimizer(m, LRS)
    (m.means.sum() * 1.0 + (m.means[:, 0] * torch.arange(4.0)).sum()).backward()
    opt.step()
    ea = opt.state[m.means]["exp_avg"].clone()
    st = AbsGSStrategy()
    st.remove(m, opt, torch.tensor([False, True, False, False]))
    st.add(m, opt, _model([0.01, 0.01]))
    new_ea = opt.state[m.means]["exp_avg"]
    assert new_ea.shape == (5, 3)
    assert torch.allclose(new_ea[:3], ea[[0, 2, 3]]) and torch.all(new_ea[3:] == 0)
    # the optimiser still steps the model tensors
    loss = m.means.sum()
    loss.backward()
    before = m.means.detach().clone()
    opt.step()
    assert not torch.allclose(before, m.means.detach())


def test_cap_limits_growth_with_message():
    m = _model([0.001] * 6)
    st = AbsGSStrategy(StrategyConfig(max_gaussians=8, min_opacity=0.0))
    _acc(st, grad_px=[1e-5] * 6, abs_px=[0] * 6)
    st.densify_and_prune(m, None, 1.0)
    assert len(m) == 8 and st.cap_hit
    assert "cap" in st.messages[0] and "--max-gaussians" in st.messages[0]
    assert st.add(m, None, _model([0.01] * 3)) == 0 and len(m) == 8


def test_ply_arrays_roundtrip():
    m = _model([0.01, 0.02])
    d = m.to_ply_arrays()
    assert set(d) == {"means", "quats_wxyz", "log_scales", "opacity_logits", "gray"}
    m2 = GaussianModel.from_ply_arrays(d)
    assert torch.allclose(m2.means, m.means) and torch.allclose(m2.log_scales, m.log_scales)
