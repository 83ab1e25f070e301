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
    kw.setdefault("iters_per_keyframe", 4)
    cfg = MapConfig(backend=_backend(), init_iterations=20, final_iterations=400,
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


def test_held_in_loss_averages_each_views_latest_loss_and_waits_for_every_view():
    from tomgs_recon.mapping.schedule import HeldIn, held_in_loss
    assert np.isnan(held_in_loss(np.full(3, np.nan)))
    assert held_in_loss(np.array([0.1, np.nan, 0.3])) == 0.2
    h = HeldIn(np.full(4, np.nan))
    kept = [0, 2, 3]                                       # input 1 is not a mapping view
    h.record([(0, 0.4)], kept)
    h.record([(2, 0.2)], kept)
    assert h.series == []                                  # view 3 has no loss yet
    h.record([(3, 0.3)], kept)
    h.record([(0, 0.1)], kept)                             # only the latest loss of a view counts
    assert np.allclose(h.series, [0.3, 0.2])
    r = HeldIn(np.full(4, np.nan))
    r.load(h.state())
    assert r.series == h.series and np.allclose(r.latest[kept], [0.1, 0.2, 0.3])
    h.reset()
    assert h.series == [] and np.isnan(h.latest).all()


def test_fit_weights_give_fitted_views_fewer_iterations():
    from tomgs_recon.mapping.schedule import fit_weights, refinement_view
    w = fit_weights(np.array([0.1, 0.1, 0.2]), 1.0)
    assert np.allclose(w, [0.25, 0.25, 0.5])
    w = fit_weights(np.array([0.1, 0.1, 0.2]), 0.5)
    assert np.allclose(w, 0.5 / 3 + 0.5 * np.array([0.25, 0.25, 0.5]))
    assert np.allclose(fit_weights(np.array([0.1, 0.3]), 0.0), [0.5, 0.5])
    assert np.allclose(fit_weights(np.array([0.1, 0.3, np.nan]), 1.0), np.array([1, 3, 3]) / 7)   # unseen = the worst
    rng = np.random.default_rng(0)
    kept = [2, 5, 7]
    first = {refinement_view(rng, kept, np.array([0.1, np.nan, np.nan]), 0.5) for _ in range(20)}
    assert first == {5, 7}                                 # views not rendered yet come first
    picks = [refinement_view(rng, kept, np.array([0.01, 0.01, 0.5]), 1.0) for _ in range(400)]
    assert picks.count(7) > 300                            # the poorly fitted view gets most iterations


def test_keyframe_done_needs_the_minimum_and_a_plateau():
    from tomgs_recon.mapping.map_config import MapConfig
    from tomgs_recon.mapping.schedule import keyframe_done
    cfg = MapConfig(kf_plateau_tol=0.05, kf_plateau_window=5, kf_min_iterations=10)
    falling = list(0.1 * 0.9 ** np.arange(20))            # -41 % per window of 5
    assert not keyframe_done(falling, 20, cfg)
    flat = [0.05] * 12
    assert not keyframe_done(flat[:8], 8, cfg)             # under the minimum
    assert keyframe_done(flat, 12, cfg)
    cfg.kf_plateau_tol = 0.0
    assert not keyframe_done(flat, 12, cfg)                # test off


def test_keyframes_end_early_once_their_loss_plateaus():
    torch.manual_seed(0)
    m = _mapper(kf_plateau_tol=0.9, kf_plateau_window=2, kf_min_iterations=4, iters_per_keyframe=30)
    m.run()
    ends = [e for e in m.log["events"] if "keyframe_converged" in e]
    assert ends and all(4 <= e["iterations"] < 30 for e in ends)
    n_map = sum(p == "map" for p in m.log["phase"])
    assert n_map == 20 + sum(e["iterations"] for e in ends) + 30 * (len(m.kept) - 1 - len(ends))


def test_the_convergence_window_counts_epochs_so_larger_maps_wait_longer():
    from tomgs_recon.mapping.schedule import epoch_window
    cfg = MapConfig(plateau_window=50, plateau_epochs=3.0)
    assert epoch_window(cfg, 9) == 50                      # the floor
    assert epoch_window(cfg, 28) == 84
    assert epoch_window(cfg, 60) == 180
    cfg.plateau_window = 0
    assert epoch_window(cfg, 60) == 0                      # test off


def test_an_early_end_with_plateau_anneal_still_ends_at_the_final_learning_rate():
    torch.manual_seed(0)
    m = _mapper(plateau_window=10, plateau_tol=0.5, final_per_view=60, plateau_anneal=True)
    planned = m.total_planned
    states = []
    m.run(checkpoint_cb=states.append)
    assert m.final_iter < 300 and m.total_planned == planned - (300 - m.final_iter)
    it = m.global_iter + m.final_iter
    end = m._lrs(it)["means"]
    unshortened = m.cfg.lr_means * m.extent * 0.01 ** (it / planned)
    # the decay is where a full-budget run would end it: as many iterations short of the plan's end
    assert np.isclose(end, m.cfg.lr_means * m.extent * 0.01 ** (it / m.total_planned)) and end < 0.5 * unshortened
    assert m.total_planned - it == planned - (m.global_iter + 300)
    r = _mapper(plateau_window=10, plateau_tol=0.5, final_per_view=60, plateau_anneal=True)
    r.load_state_dict(states[-1])
    assert r.total_planned == m.total_planned             # a resumed run keeps the shortened plan


def _mapper_with_duplicate(**kw):
    """Six inputs, the fourth a copy of the third (same pose and image): the keyframe test drops it
    (and, on this short sequence, some others)."""
    img, depth, T_cw, cam, _ = _sequence(n=12, w=48, h=40)
    kf = [1, 3, 6, 6, 8, 11]
    cfg = MapConfig(backend=_backend(), init_iterations=20, iters_per_keyframe=4, final_iterations=400,
                    final_per_view=10.0, final_coarse_iterations=0, densify_every=0, spawn_downsample_first=4,
                    spawn_downsample=8, plateau_tol=0.0, appearance=AppearanceConfig(enabled=False), **kw)
    return Mapper(img[kf], T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg)


def test_the_refinement_budget_counts_the_kept_views_not_the_dropped_keyframes():
    torch.manual_seed(0)
    every = _mapper_with_duplicate(budget_kept_views=False)
    every.run()
    assert 3 in every.dropped and every.final_iter == 60            # 10 x 6 inputs
    m = _mapper_with_duplicate(budget_kept_views=True)
    planned = m.total_planned
    assert m.n_final == 60                                           # before any keyframe test
    states = []
    m.run(checkpoint_cb=states.append)
    n_kept = 6 - len(m.dropped)
    assert 3 in m.dropped and len(m.kept) == n_kept and m.final_iter == 10 * n_kept
    assert m.total_planned == planned - 10 * len(m.dropped)          # the learning-rate decay ends with it
    assert np.isclose(m._lrs(m.total_planned)["means"], 0.01 * m.cfg.lr_means * m.extent)
    r = _mapper_with_duplicate(budget_kept_views=True)
    r.load_state_dict(states[0])                                     # saved while mapping, after the drops
    assert r.phase == "map" and (r.n_final, r.total_planned) == (m.final_iter, m.total_planned)


def test_a_refinement_that_does_not_densify_accumulates_no_statistics():
    torch.manual_seed(0)
    counts = {}
    for frac in (0.0, 0.5):
        m = _mapper(final_per_view=8.0, plateau_tol=0.0, final_densify_fraction=frac)
        seen = []
        m.run(on_step=lambda: seen.append((m.phase, m.strategy_state["count"].sum().item())))
        counts[frac] = [c for phase, c in seen if phase == "final"]
    assert len(set(counts[0.0])) == 1                  # no densification follows: the statistics stay as they were
    assert len(set(counts[0.5])) > 1                   # the densifying part still counts its views
