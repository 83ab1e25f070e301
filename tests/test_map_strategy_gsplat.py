"""gsplat's own strategies behind the mapper: the params/optimizers/info layout the adapter hands a
gsplat ``Strategy`` (checked without gsplat, with a strategy that edits rows the way gsplat's ops
do), and, where gsplat imports, its ``DefaultStrategy`` driving a few CPU mapping iterations."""
import sys

import numpy as np
import pytest
import torch

from tomgs_recon.errors import InputError
from tomgs_recon.mapping.gaussians import GaussianModel
from tomgs_recon.mapping.raster import random_scene, rasterize
from tomgs_recon.mapping.strategy import (AbsGSStrategy, StrategyConfig, apply_params, make_optimizer,
                                          make_strategy, model_optimizers, model_params)
from tomgs_recon.mapping.strategy_gsplat import (GsplatStrategy, gsplat_info, gsplat_optimizers,
                                                 gsplat_params)

try:
    import gsplat.strategy  # noqa: F401
    HAS_GSPLAT = True
except ImportError:
    HAS_GSPLAT = False
W, H = 40, 32
LRS = dict(means=1e-3, quats=1e-3, log_scales=1e-3, opacity_logits=1e-2, gray=1e-2)


def _model(n=30):
    means, quats, scales, opac, gray, _, _ = random_scene(n, W, H, seed=3)
    m = GaussianModel(means, quats, torch.log(scales), torch.logit(opac), gray,
                      kf_id=torch.arange(n, dtype=torch.int64) % 3)
    return m, make_optimizer(m, LRS)


def _views(m, shifts=(0.0, 1.0)):
    """Two renders of ``m`` (camera moved along x) after one backward of their summed losses."""
    outs = []
    for dx in shifts:
        T = torch.eye(4)
        T[0, 3] = dx
        K = torch.tensor([[float(W), 0, (W - 1) / 2], [0, float(W), (H - 1) / 2], [0, 0, 1.0]])
        outs.append(rasterize(m.means, m.quats, m.scales, m.opacities, m.gray, T, K, W, H, backend="torch"))
    return outs


def _step(st, m, opt, state, step, refine_allowed=True):
    """One mapper-style iteration: pre-backward, backward of the summed view losses, Adam step,
    post-backward (the order of Mapper._step)."""
    opt.zero_grad(set_to_none=True)
    outs = _views(m)
    info = {"means2d": [o.means2d for o in outs], "radii": [o.radii for o in outs], "width": W, "height": H,
            "refine_allowed": refine_allowed}
    params = model_params(m)
    st.step_pre_backward(params, model_optimizers(opt), state, step, info)
    sum(((o.gray - 0.3) ** 2).mean() for o in outs).backward()
    info["absgrad"] = [o.absgrad() for o in outs]
    opt.step()
    params = model_params(m)
    out = st.step_post_backward(params, model_optimizers(opt), state, step, info)
    apply_params(m, params)
    return out, info


class _RowDropper:
    """A gsplat-style strategy: checks the layout, accumulates the gradient norm per Gaussian and
    removes the first Gaussian by replacing each optimiser's one tensor and moving its moments, as
    gsplat's ``strategy/ops.py`` does."""

    def __init__(self):
        self.calls = []
        self.refine_every, self.refine_start_iter, self.refine_stop_iter = 1, 0, 10 ** 9

    def initialize_state(self, scene_scale=1.0):
        return {"grad2d": None, "scene_scale": scene_scale}

    def check_sanity(self, params, optimizers):
        assert {k for k, v in params.items() if v.requires_grad} == set(optimizers)
        assert all(len(o.param_groups) == 1 for o in optimizers.values())

    def step_post_backward(self, params, optimizers, state, step, info, packed=False):
        self.calls.append((step, info))
        n = len(params["means"])
        sel = (info["radii"] > 0).all(-1)
        if state["grad2d"] is None:
            state["grad2d"] = torch.zeros(n)
        state["grad2d"].index_add_(0, torch.where(sel)[1], info["means2d"].grad[sel].norm(dim=-1))
        keep = torch.arange(n) > 0
        for name in list(params):
            p = params[name]
            new = torch.nn.Parameter(p[keep], requires_grad=p.requires_grad)
            if name in optimizers:
                o = optimizers[name]
                st = o.state.pop(p)
                o.state[new] = {k: (v if k == "step" else v[keep]) for k, v in st.items()}
                o.param_groups[0]["params"] = [new]
            params[name] = new
        state["grad2d"] = state["grad2d"][keep]


def test_params_optimizers_and_info_in_gsplat_layout():
    m, opt = _model()
    n = len(m)
    gp = gsplat_params(model_params(m))
    assert set(gp) == {"means", "quats", "scales", "opacities", "gray", "kf_id"}
    assert gp["scales"] is m.log_scales and gp["opacities"] is m.opacity_logits and gp["means"] is m.means
    go = gsplat_optimizers(model_params(m), model_optimizers(opt))
    assert set(go) == {"means", "quats", "scales", "opacities", "gray"}
    for name, o in go.items():
        assert len(o.param_groups) == 1 and o.param_groups[0]["params"][0] is gp[name] and o.state is opt.state
    outs = _views(m)
    for o in outs:
        o.means2d.retain_grad()
    sum(o.gray.mean() for o in outs).backward()
    info = gsplat_info({"means2d": [o.means2d for o in outs], "radii": [o.radii for o in outs],
                        "absgrad": [o.absgrad() for o in outs], "width": W, "height": H})
    assert info["n_cameras"] == 2 and info["width"] == W and info["height"] == H and info["gaussian_ids"] is None
    m2 = info["means2d"]
    assert m2.shape == (2, n, 2) and m2.is_leaf
    # per-view gradients / C: gsplat multiplies by n_cameras to undo its batch mean
    assert torch.allclose(m2.grad, torch.stack([o.means2d.grad for o in outs]) / 2)
    assert torch.allclose(m2.absgrad, torch.stack([o.absgrad() for o in outs]) / 2)
    assert m2.grad.abs().sum() > 0
    r = info["radii"]
    assert r.shape == (2, n, 2) and torch.equal(r[..., 0], r[..., 1])
    assert torch.equal(r[..., 0], torch.stack([o.radii for o in outs]))
    assert ((r > 0).all(-1).sum(-1) < n).any()       # the shifted views cull some Gaussians


def test_adapter_drives_a_gsplat_style_strategy_on_the_mappers_adam():
    m, opt = _model()
    n = len(m)
    gs = _RowDropper()
    st = GsplatStrategy(gs, refine_every=1)
    state = st.initialize_state(2.0)
    st.check_sanity(model_params(m), model_optimizers(opt))
    _, info = _step(st, m, opt, state, 0)
    step, seen = gs.calls[0]
    assert step == 1                                   # gsplat refines on step % every: the mapper's it + 1
    assert seen["means2d"].shape == (2, n, 2)
    vis = (torch.stack([r for r in info["radii"]]) > 0)
    expect = sum((g.grad / 2).norm(dim=-1) * v for g, v in zip(info["means2d"], vis))
    assert torch.allclose(state["grad2d"], expect[1:])
    assert len(m) == n - 1 and m.kf_id.device.type == "cpu" and m.kf_id.tolist() == (torch.arange(1, n) % 3).tolist()
    for g in opt.param_groups:                         # the mapper's Adam holds the edited tensors
        t = getattr(m, g["name"])
        assert g["params"][0] is t and opt.state[t]["exp_avg"].shape == t.shape
    # not allowed (refinement after final_densify_fraction): gsplat is not called at all
    assert _step(st, m, opt, state, 1, refine_allowed=False)[0] is None and len(gs.calls) == 1
    # the mapper's own operations keep gsplat's row statistics aligned, other tensors untouched
    state["binoms"] = torch.ones(len(m))
    new = GaussianModel.from_points(np.zeros((4, 3)) + [0, 0, 3.0], np.full(4, 0.5), np.full(4, 0.01), kf_id=7)
    params = model_params(m)
    assert st.add_gaussians(params, model_optimizers(opt), state, new) == 4
    apply_params(m, params)
    assert state["grad2d"].shape == (n + 3,) and state["grad2d"][-4:].eq(0).all()
    assert state["binoms"].shape == (n - 1,)
    params = model_params(m)
    gone = st.prune_unobserved(params, model_optimizers(opt), state, torch.zeros(len(m)), [7])
    apply_params(m, params)
    assert int(gone.sum()) == 4 and len(m) == n - 1 and state["grad2d"].shape == (n - 1,)


def test_strategy_choice_errors_name_the_option(monkeypatch):
    with pytest.raises(InputError, match="--strategy bogus"):
        make_strategy("bogus", StrategyConfig(), 10, 0)
    assert isinstance(make_strategy("tomgs", StrategyConfig(), 10, 0), AbsGSStrategy)
    monkeypatch.setitem(sys.modules, "gsplat", None)          # gsplat not installed
    monkeypatch.delitem(sys.modules, "gsplat.strategy", raising=False)
    with pytest.raises(InputError, match="--strategy gsplat-default: needs the gsplat package"):
        make_strategy("gsplat-default", StrategyConfig(), 10, 0)

    class MCMCStrategy(_RowDropper):
        pass
    with pytest.raises(InputError, match="gsplat-mcmc needs CUDA"):
        GsplatStrategy(MCMCStrategy(), device="cpu")


@pytest.mark.skipif(not HAS_GSPLAT, reason="needs the gsplat package")
def test_gsplat_default_statistics_equal_absgs_statistics():
    """Same renders: gsplat's accumulated gradient norm and view count are the project's AbsGS ones."""
    m, opt = _model()
    st = make_strategy("gsplat-default", StrategyConfig(), 100, 0)
    state = st.initialize_state(1.0)
    _, info = _step(st, m, opt, state, 0)
    ref = AbsGSStrategy()
    rs = ref.initialize_state(1.0)
    for g, a, r in zip(info["means2d"], info["absgrad"], info["radii"]):
        ref.accumulate(rs, g.grad, a, r, W, H)
    assert torch.allclose(state["grad2d"], rs["grad_accum"], rtol=1e-5, atol=1e-9)
    assert torch.equal(state["count"], rs["count"])


@pytest.mark.skipif(not HAS_GSPLAT, reason="needs the gsplat package")
def test_gsplat_default_strategy_maps_on_cpu_and_resumes(tmp_path):
    from tomgs_formats.checkpoint import load_checkpoint, save_checkpoint
    from tomgs_recon.geometry.camera import invert_pose
    from tomgs_recon.mapping.appearance import AppearanceConfig
    from tomgs_recon.mapping.mapper import MapConfig, Mapper
    from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence

    s = simulate_sequence(SimConfig(frames=7, width=48, height=40, seed=0))
    raw = s.raw.astype(np.float64)
    img = np.clip((raw - raw.min()) / (raw.max() - raw.min()), 0, 1).astype(np.float32)[::2]
    T_cw, depth = invert_pose(s.T_wc)[::2], s.depth.astype(np.float32)[::2]
    cfg = MapConfig(backend="torch", densification="gsplat-default", init_iterations=12, iters_per_keyframe=3,
                    final_iterations=4, final_coarse_iterations=0, densify_every=4, densify_from=2, coarse_factor=1,
                    spawn_downsample_first=8, spawn_downsample=16, checkpoint_every_keyframes=2,
                    appearance=AppearanceConfig(enabled=False))
    args = (img, T_cw, depth, np.ones_like(depth, bool), s.camera, cfg)
    ck = tmp_path / "ck.npz"
    mp = Mapper(*args)
    mp.run(checkpoint_cb=lambda st: None if ck.exists() else save_checkpoint(ck, st))
    ev = [e["densify"] for e in mp.log["events"] if "densify" in e]
    assert ev and all(e["gsplat"] == "DefaultStrategy" for e in ev)
    assert [e for e in ev if e["gaussians"] != e["before"]]          # gsplat's own surgery edited rows
    assert all((e["iter"] + 1) % 4 == 0 and e["iter"] >= 2 for e in mp.log["events"] if "densify" in e)
    n = len(mp.model)
    for g in mp.opt.param_groups:
        t = getattr(mp.model, g["name"])
        assert g["params"][0] is t and mp.opt.state[t]["exp_avg"].shape == t.shape and t.shape[0] == n
    assert mp.strategy_state["grad2d"].shape == (n,) and np.isfinite(mp.model.means.detach().numpy()).all()
    # the gsplat state goes through the checkpoint file and the map resumes from it
    back = Mapper(*args)
    back.load_state_dict(load_checkpoint(ck))
    assert back.next_cand < len(img)
    back.run()
    assert back.phase == "done" and len(back.model) > 0
    assert back.strategy_state["grad2d"].shape == (len(back.model),)
