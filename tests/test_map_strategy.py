"""AbsGS densification / pruning on gsplat's Strategy protocol, observation prune, cap and the
Adam-state surgery of strategy_ops on constructed cases."""
import numpy as np
import pytest
import torch

from tomgs_recon.mapping.gaussians import GaussianModel
from tomgs_recon.mapping.strategy import (AbsGSStrategy, StrategyConfig, apply_params, make_optimizer,
                                          model_optimizers, model_params)
from tomgs_recon.mapping.strategy_ops import append_rows, duplicate_rows, remove_rows, split_rows

W = H = 100          # NDC factor (W/2, H/2) = 50
LRS = dict(means=1e-3, quats=1e-3, log_scales=1e-3, opacity_logits=1e-2, gray=1e-2)


def _model(scales, opac=0.5, kf=0):
    n = len(scales)
    xyz = np.stack([np.linspace(-1, 1, n), np.zeros(n), np.full(n, 3.0)], 1)
    return GaussianModel.from_points(xyz, np.full(n, 0.5), np.asarray(scales, float), opacity=opac, kf_id=kf)


def _acc(st, state, grad_px, abs_px, radii=None, views=2):
    n = len(grad_px)
    g = torch.tensor(np.stack([grad_px, np.zeros(n)], 1), dtype=torch.float32)
    a = torch.tensor(np.stack([abs_px, np.zeros(n)], 1), dtype=torch.float32)
    r = torch.full((n,), 5, dtype=torch.int32) if radii is None else torch.as_tensor(radii, dtype=torch.int32)
    for _ in range(views):
        st.accumulate(state, g, a, r, W, H)


def _call(method, m, opt, state, *args):
    """A strategy method on a GaussianModel and its make_optimizer Adam."""
    params = model_params(m)
    out = method(params, model_optimizers(opt), state, *args)
    apply_params(m, params)
    return out


def _densify(st, m, opt, state):
    return _call(st.densify_and_prune, m, opt, state)


def test_clone_uses_signed_grad_split_uses_abs_grad():
    # extent 1, percent_dense 0.01: scale 0.001 is small (clone side), 0.05 large (split side)
    scales = [0.001, 0.001, 0.05, 0.05]
    m = _model(scales)
    opt = make_optimizer(m, LRS)
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    state = st.initialize_state(1.0)
    hi, lo = 1e-5, 1e-6                      # px; ×50 -> 5e-4 (above both thresholds) / 5e-5 (below)
    _acc(st, state, grad_px=[hi, lo, hi, lo], abs_px=[lo, hi, lo, hi])
    info = _densify(st, m, opt, state)
    # #0 cloned (signed high), #1 not (only abs high), #2 not split (abs low), #3 split into 2
    assert info["cloned"] == 1 and info["split"] == 1
    assert len(m) == 4 + 1 + 1
    s = m.scales.detach().amax(1)
    assert int((torch.isclose(s, torch.tensor(0.05 / 1.6), rtol=1e-4)).sum()) == 2
    assert int((torch.isclose(s, torch.tensor(0.001), rtol=1e-4)).sum()) == 3
    assert int((torch.isclose(s, torch.tensor(0.05), rtol=1e-4)).sum()) == 1
    # optimiser follows the model tensors
    assert [g["params"][0] is getattr(m, g["name"]) for g in opt.param_groups] == [True] * 5
    assert state["count"].numel() == len(m) and float(state["count"].sum()) == 0.0


def test_thresholds_are_in_ndc_units():
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    for grad, cloned in ((0.00021, 1), (0.00019, 0)):     # just above / below 0.0002 in NDC
        m, state = _model([0.001]), st.initialize_state(1.0)
        _acc(st, state, grad_px=[grad / 50], abs_px=[0.0])
        assert _densify(st, m, None, state)["cloned"] == cloned


def test_invisible_views_do_not_count():
    m = _model([0.001, 0.001])
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0))
    state = st.initialize_state(1.0)
    _acc(st, state, grad_px=[1e-5, 1e-5], abs_px=[0, 0], radii=[5, 0])
    assert float(state["count"][1]) == 0 and float(state["count"][0]) == 2
    assert _densify(st, m, None, state)["cloned"] == 1


def test_prune_opacity_screen_and_world_size():
    m = _model([0.01, 0.01, 0.01, 0.2])              # #3 world scale 0.2 > 0.1 x extent 1
    with torch.no_grad():
        m.opacity_logits[1] = -4.0                     # sigmoid = 0.018 < 0.05
    st = AbsGSStrategy()
    state = st.initialize_state(1.0)
    _acc(st, state, [0, 0, 0, 0], [0, 0, 0, 0], radii=[5, 5, 25, 5])   # #2 screen radius 25 > 20
    info = _densify(st, m, None, state)
    assert info["pruned"] == 3 and len(m) == 1
    assert float(m.opacities[0]) == pytest.approx(0.5)


def test_observation_prune_only_newest_keyframes():
    a, b = _model([0.01] * 3, kf=1), _model([0.01] * 3, kf=7)
    m = a.cat(b)
    st = AbsGSStrategy()
    n_obs = torch.tensor([0, 1, 5, 0, 2, 3])
    removed = _call(st.prune_unobserved, m, None, st.initialize_state(), n_obs, [5, 6, 7])
    assert removed.tolist() == [False, False, False, True, True, False] and len(m) == 4  # kf 7, n_obs 0 / 2
    assert m.kf_id.tolist() == [1, 1, 1, 7]


def test_adam_state_kept_for_survivors_zero_for_new():
    m = _model([0.01] * 4)
    opt = make_optimizer(m, LRS)
    (m.means.sum() * 1.0 + (m.means[:, 0] * torch.arange(4.0)).sum()).backward()
    opt.step()
    ea = opt.state[m.means]["exp_avg"].clone()
    st = AbsGSStrategy()
    state = st.initialize_state()
    params = model_params(m)
    assert remove_rows(params, model_optimizers(opt), torch.tensor([False, True, False, False]), state) == 1
    apply_params(m, params)
    _call(st.add_gaussians, m, opt, state, _model([0.01, 0.01]))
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
    state = st.initialize_state(1.0)
    _acc(st, state, grad_px=[1e-5] * 6, abs_px=[0] * 6)
    _densify(st, m, None, state)
    assert len(m) == 8 and state["cap_hit"]
    assert "cap" in state["messages"][0] and "--max-gaussians" in state["messages"][0]
    assert _call(st.add_gaussians, m, None, state, _model([0.01] * 3)) == 0 and len(m) == 8


def test_ply_arrays_roundtrip():
    m = _model([0.01, 0.02])
    d = m.to_ply_arrays()
    assert set(d) == {"means", "quats_wxyz", "log_scales", "opacity_logits", "gray"}
    m2 = GaussianModel.from_ply_arrays(d)
    assert torch.allclose(m2.means, m.means) and torch.allclose(m2.log_scales, m.log_scales)


def test_ops_edit_rows_moments_and_stats_together():
    m = _model([0.01, 0.02, 0.03])
    opt = make_optimizer(m, LRS)
    m.means.sum().backward()
    opt.step()
    params, opts = model_params(m), model_optimizers(opt)
    state = {"count": torch.tensor([1.0, 2.0, 3.0]), "scene_scale": 1.0}
    assert duplicate_rows(params, opts, torch.tensor([False, True, False]), state) == 1
    assert params["kf_id"].tolist() == [0, 0, 0, 0] and state["count"].tolist() == [1, 2, 3, 0]
    assert torch.equal(params["log_scales"][3], params["log_scales"][1])
    assert split_rows(params, opts, torch.tensor([True, False, False, False]), 2, 1.6,
                      torch.Generator().manual_seed(0), state) == 1
    ls = params["log_scales"].detach()
    assert len(ls) == 5 and torch.allclose(ls[3:], torch.log(torch.tensor(0.01 / 1.6)).expand(2, 3))
    assert state["count"].tolist() == [2, 3, 0, 0, 0]
    ea = opt.state[params["means"]]["exp_avg"]
    assert ea.shape == (5, 3) and torch.all(ea[:2] != 0) and torch.all(ea[2:] == 0)
    assert remove_rows(params, opts, torch.tensor([True, False, False, False, False]), state) == 1
    assert append_rows(params, opts, model_params(_model([0.5], kf=4)), state) == 1
    apply_params(m, params)
    assert len(m) == 5 and m.kf_id.tolist() == [0, 0, 0, 0, 4] and state["count"].numel() == 5
    assert [g["params"][0] is getattr(m, g["name"]) for g in opt.param_groups] == [True] * 5


def test_protocol_accumulates_every_step_refines_on_schedule():
    st = AbsGSStrategy(StrategyConfig(min_opacity=0.0), refine_every=3, refine_start=2)
    m = _model([0.001, 0.001])
    opt = make_optimizer(m, LRS)
    state = st.initialize_state(1.0)
    st.check_sanity(model_params(m), model_optimizers(opt))
    with pytest.raises(ValueError):
        st.check_sanity({}, {})
    refined = []
    for step in range(6):
        means2d = m.means[:, :2] * 1.0                 # a non-leaf "projection" of every Gaussian
        info = {"means2d": [means2d], "radii": [torch.full((len(m),), 4)], "width": W, "height": H}
        _call(st.step_pre_backward, m, opt, state, step, info)
        (means2d[0, 0] * 1e-3).backward()              # only Gaussian 0 gets a gradient
        assert means2d.grad is not None
        info["absgrad"] = [means2d.grad.abs()]
        info["refine_allowed"] = step != 5
        counts = _call(st.step_post_backward, m, opt, state, step, info)
        refined.append(counts is not None)
        opt.zero_grad(set_to_none=True)
        if counts is not None:
            assert counts["cloned"] == 1 and counts["gaussians"] == len(m)
    assert refined == [False, False, True, False, False, False]   # step 5 is on schedule but not allowed
    assert len(m) == 3 and state["count"].tolist() == [3, 3, 3]   # steps 3-5, counted after the reset
