"""Proxy depth (eq. 12-13): scale/shift recovery, disparity priors, cleaning, fallbacks."""
import numpy as np
import pytest

from tomgs_recon.mapping.proxy_depth import (ProxyDepthConfig, clean_prior, fit_scale_shift,
                                             proxy_depth)


def _scene(h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    depth = 2.0 + 0.02 * u + 0.01 * v + 0.2 * np.sin(u / 7.0)     # smooth, positive
    valid = rng.uniform(size=(h, w)) > 0.4                         # 60 % multi-view consistent
    return depth.astype(np.float32), valid


def test_fit_scale_shift_exact():
    x = np.linspace(0.1, 3, 50)
    th, ga = fit_scale_shift(x, 2.5 * x - 0.7)
    assert th == pytest.approx(2.5, abs=1e-9) and ga == pytest.approx(-0.7, abs=1e-9)
    with pytest.raises(ValueError):
        fit_scale_shift(np.ones(10), np.arange(10.0))


def test_depth_prior_recovers_scale_shift_and_fills():
    depth, valid = _scene()
    theta, gamma = 1.7, 0.3
    prior = (depth - gamma) / theta                  # so that theta*prior + gamma = depth
    r = proxy_depth(depth * valid, valid, prior, "depth", ProxyDepthConfig(erode_iterations=0))
    assert r.used_prior
    assert r.scale == pytest.approx(theta, rel=1e-4) and r.shift == pytest.approx(gamma, abs=1e-4)
    assert r.valid.all()
    np.testing.assert_allclose(r.depth, depth, rtol=1e-4)
    # tracked depth is kept where valid, exactly (eq. 13)
    assert np.array_equal(r.depth[valid], depth[valid])


def test_disparity_prior_aligned_in_disparity_space():
    depth, valid = _scene(seed=1)
    theta, gamma = 0.5, 0.05
    disp = (1.0 / depth - gamma) / theta              # affine-invariant disparity prior
    r = proxy_depth(np.where(valid, depth, 0), valid, disp, "disparity", ProxyDepthConfig(erode_iterations=0))
    assert r.scale == pytest.approx(theta, rel=1e-4) and r.shift == pytest.approx(gamma, abs=1e-5)
    np.testing.assert_allclose(r.depth[~valid], depth[~valid], rtol=1e-3)


def test_cleaning_drops_outliers_erodes_and_inpaints():
    p = np.full((40, 40), 2.0, np.float32)
    p[20, 20] = 100.0                                   # > 4x mean: dropped
    p[5:8, 5:8] = 0.0                                   # invalid hole
    filled, eroded = clean_prior(p)
    assert not eroded[20, 20] and not eroded[6, 6]
    assert not eroded[20, 15] and eroded[20, 30]       # 5 iterations of 3x3 erosion around the outlier
    assert np.all(np.isfinite(filled)) and np.abs(filled - 2.0).max() < 1e-3   # inpainted with the surroundings
    # the outlier never reaches the fit: scale/shift still exact
    depth = np.full((40, 40), 4.0, np.float32) + np.linspace(0, 1, 40)[None]
    prior = (depth - 1.0) / 2.0
    prior[20, 20] = 1e3
    r = proxy_depth(depth, np.ones_like(depth, bool), prior, "depth")
    assert r.scale == pytest.approx(2.0, rel=1e-4) and r.shift == pytest.approx(1.0, abs=1e-3)


def test_without_prior_masks_high_error_pixels():
    depth, valid = _scene()
    r = proxy_depth(depth, valid, None)
    assert not r.used_prior
    assert np.array_equal(r.valid, valid)
    assert np.all(r.depth[~valid] == 0) and np.array_equal(r.depth[valid], depth[valid])


def test_too_few_fit_pixels_falls_back_to_tracked():
    depth, _ = _scene()
    valid = np.zeros_like(depth, bool)
    valid[0, :50] = True
    r = proxy_depth(depth, valid, depth * 0.5, "depth", ProxyDepthConfig(unverified_fallback=False))
    assert not r.used_prior and r.valid.sum() == 50 and not r.unverified


@pytest.mark.parametrize("prior", [None, "depth"])
def test_no_consistent_pixel_uses_the_tracked_depth_unverified(prior):
    """A keyframe of a slow or short clip has no multi-view-consistent pixel: without the fallback
    the map would start from nothing; with it, every pixel with a tracked depth is used and marked."""
    depth, _ = _scene()
    depth[:4] = 0.0                                        # no tracked depth there
    none = np.zeros_like(depth, bool)
    p = None if prior is None else depth * 0.5 + 0.1
    off = proxy_depth(depth, none, p, "depth", ProxyDepthConfig(unverified_fallback=False))
    assert off.valid.sum() == 0 and not off.unverified
    r = proxy_depth(depth, none, p, "depth")
    assert r.unverified and np.array_equal(r.valid, depth > 0)
    assert np.array_equal(r.depth[depth > 0], depth[depth > 0]) and np.all(r.depth[:4] == 0)


def test_bad_kind_raises():
    depth, valid = _scene()
    with pytest.raises(ValueError):
        proxy_depth(depth, valid, depth, "metric")


def test_the_map_stage_stops_with_the_reason_when_no_keyframe_has_depth(tmp_path, caplog):
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.errors import TrackingFailure
    from tomgs_recon.stages.map import _check_proxy_depth
    ws = Workspace(tmp_path)
    fits = [{"index": 3, "unverified": True, "valid_fraction": 0.0},
            {"index": 8, "unverified": False, "valid_fraction": 0.0}]
    with pytest.raises(TrackingFailure, match="none of the 2 mapping keyframes has a valid depth pixel"):
        _check_proxy_depth(ws, [3, 8], fits)
    fits[0]["valid_fraction"] = 0.9
    _check_proxy_depth(ws, [3, 8], fits)
    assert "1 of 2 keyframes have too few multi-view-consistent" in caplog.text
