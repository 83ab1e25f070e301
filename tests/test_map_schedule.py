"""Mapping schedule: budgets that scale with the map, the plateau test, and a refinement that ends
when the map alone has converged (and resumes with the shortened plan)."""
import numpy as np
import torch

from tests.test_map_mapper import _backend, _sequence
from tomgs_recon.mapping.appearance import AppearanceConfig
from tomgs_recon.mapping.losses import map_alone_l1
from tomgs_recon.mapping.mapper import MapConfig, Mapper
from tomgs_recon.mapping.schedule import plateaued, scaled_budget


def test_scaled_budget_grows_with_views_and_respects_the_cap():
    assert scaled_budget(0, 40, 1000) == 1000
    assert scaled_budget(20, 9, 1000) == 180
    assert scaled_budget(20, 60, 1000) == 1000
    assert scaled_budget(2.5, 3, 100) == 8


def test_plateaued_needs_two_windows_and_a_small_relative_gain():
    falling = list(np.linspace(1.0, 0.5, 40))
    assert not plateaued(falling[:19], 10, 0.01)          # fewer than two windows
    assert not plateaued(falling, 10, 0.01)               # still falling ~25 % per window
    flat = falling + [0.5] * 20
    assert plateaued(flat, 10, 0.01)
    assert not plateaued(flat, 10, 0.0)                    # test off
    rng = np.random.default_rng(0)
    noisy = list(0.3 + 0.02 * rng.standard_normal(200))
    assert plateaued(noisy, 50, 0.02)


def test_map_alone_l1_ignores_a_global_gain_and_offset():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(20, 30, generator=g)
    assert map_alone_l1(x, 0.7 * x + 0.1) < 1e-6
    assert map_alone_l1(x, torch.rand(20, 30, generator=g)) > 0.1
    m = torch.zeros(20, 30, dtype=torch.bool)
    m[:, :15] = True
    y = 0.7 * x + 0.1
    y[:, 15:] = 5.0                                        # outside the mask: ignored
    assert map_alone_l1(x, y, m) < 1e-6


def _mapper(**kw):
    img, depth, T_cw, cam, _ = _sequence(n=12, w=48, h=40)
    kf = [1, 3, 6, 8, 11]
    kw.setdefault("final_per_view", 0.0)
    cfg = MapConfig(backend=_backend(), init_iterations=20, iters_per_keyframe=4, final_iterations=400,
                    final_coarse_iterations=0, densify_every=0, spawn_downsample_first=4,
                    spawn_downsample=8, appearance=AppearanceConfig(enabled=False), **kw)
    return Mapper(img[kf], T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg)


def test_refinement_stops_when_the_map_alone_has_converged_and_resumes_with_the_shorter_plan():
    torch.manual_seed(0)
    full = _mapper(plateau_window=10, plateau_tol=0.0)
    assert full.n_final == 400
    m = _mapper(plateau_window=10, plateau_tol=0.5, final_per_view=60)   # 60 x 5 inputs = 300
    assert m.n_final == 300
    states = []
    m.run(checkpoint_cb=states.append)
    assert m.phase == "done"
    assert 20 <= m.final_iter < 300, m.final_iter      # ended at the first plateau test that held
    assert m.stopped_early == [m.final_iter]
    assert any(e.get("converged") == "refinement" for e in m.log["events"])
    done = states[-1]
    assert done["n_final"] == m.final_iter
    r = _mapper(plateau_window=10, plateau_tol=0.5, final_per_view=60)
    r.load_state_dict(done)
    assert r.n_final == m.final_iter and r.phase == "done"
