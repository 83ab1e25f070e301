"""Mapping views read on demand: a run through a lazy source holds at most its LRU bound of decoded
views and gives the same map as the stacked-array path; the streamed statistics equal the pooled
ones (median depth, radiometric normalisation)."""
import weakref

import numpy as np
import pytest

from tomgs_recon.mapping.appearance import AppearanceConfig
from tomgs_recon.mapping.keyframes import scene_extent
from tomgs_recon.mapping.mapper import MapConfig, Mapper, train_map
from tomgs_recon.mapping.radiometry import fit_normalisation
from tomgs_recon.mapping.views import ViewSource, pooled_median


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 1001])
def test_pooled_median_equals_numpy(n):
    rng = np.random.default_rng(n)
    a = (rng.lognormal(0.5, 1.0, n) * rng.choice([1.0, 1e-3, 1e3], n)).astype(np.float32)
    a[: n // 3] = a[0]                                   # ties across the middle ranks
    parts = np.array_split(a, 5)
    assert pooled_median(lambda: iter(parts)) == float(np.median(a))
    assert pooled_median(lambda: iter([np.zeros(0, np.float32)])) is None


def _scene(n=8, w=40, h=32):
    from tomgs_recon.geometry.camera import invert_pose
    from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=n, width=w, height=h, seed=1))
    raw = s.raw.astype(np.float64)
    img = np.clip((raw - raw.min()) / (np.ptp(raw) + 1e-9), 0, 1).astype(np.float32)
    return img, s.depth.astype(np.float32), invert_pose(s.T_wc), s.camera


class _Counting:
    """Loader of copies of stacked arrays that counts the decoded arrays alive."""

    def __init__(self, img, depth, valid):
        self.img, self.depth, self.valid = img, depth, valid
        self.alive = self.most = self.calls = 0

    def _track(self, a: np.ndarray) -> np.ndarray:
        a = a.copy()
        self.alive += 1
        self.most = max(self.most, self.alive)
        weakref.finalize(a, self._gone)
        return a

    def _gone(self) -> None:
        self.alive -= 1

    def image(self, k):
        self.calls += 1
        return self._track(self.img[k])

    def depth_of(self, k):
        return self.depth[k].copy(), self.valid[k].copy()


@pytest.mark.parametrize("coarse", [1, 2])
def test_lazy_source_bounded_and_same_map(coarse):
    img, depth, T_cw, cam = _scene()
    valid = np.ones_like(depth, bool)
    valid[:, :4] = False
    support = np.zeros(len(img), bool)
    support[[3, 6]] = True
    cfg = MapConfig(backend="torch", init_iterations=6, iters_per_keyframe=3, final_iterations=12,
                    final_coarse_per_view=1.0, views_per_iter=2, random_past=1, densify_every=4,
                    densify_from=2, spawn_downsample_first=4, spawn_downsample=8, coarse_factor=coarse,
                    window_size=3, covis_filter=False, plateau_tol=0.0,
                    appearance=AppearanceConfig(enabled=True))
    ref, log_ref = train_map(img, T_cw, depth, valid, cam, cfg, progress=False, support=support)
    cnt = _Counting(img, depth, valid)
    cache = 4
    src = ViewSource(len(img), img.shape[1], img.shape[2], cnt.image, cnt.depth_of, cache=cache)
    lazy, log_lazy = train_map(src, T_cw, None, None, cam, cfg, progress=False, support=support)
    assert cnt.most <= cache                        # never more decoded views than the LRU holds
    assert cnt.calls > cache + len(img) // 2        # ... so views were evicted and read again
    assert log_lazy["keyframes_used"] == log_ref["keyframes_used"]
    assert log_lazy["loss"] == log_ref["loss"]
    for key in ("means", "log_scales", "opacity_logits", "gray"):
        np.testing.assert_array_equal(getattr(lazy, key).numpy(), getattr(ref, key).numpy())
    np.testing.assert_array_equal(log_lazy["appearance"], log_ref["appearance"])


def test_extent_and_median_depth_streamed():
    img, depth, T_cw, cam = _scene(n=5)
    valid = depth > np.median(depth)
    support = np.array([False, False, True, False, False])
    m = Mapper(img, T_cw, depth, valid, cam, MapConfig(backend="torch"), support=support)
    real = ~support
    assert m.extent == scene_extent(T_cw[real], depth[real], valid[real])
    assert m.median_depth[1] == np.median(depth[1][valid[1]]) and m.median_depth[2] == 1.0
    with pytest.raises(ValueError, match="camera"):
        Mapper(img[:, :, :-2], T_cw, depth[:, :, :-2], valid[:, :, :-2], cam, MapConfig(backend="torch"))


def test_normalisation_streamed_equals_pooled_subsample():
    rng = np.random.default_rng(3)
    frames = [rng.integers(6000, 9000, (13, 17)).astype(np.uint16) for _ in range(7)]
    mask = rng.random((13, 17)) > 0.3
    for m in (None, mask):
        pooled = np.concatenate([(f[m] if m is not None else f.ravel()).astype(np.float64) for f in frames])
        sub = pooled[:: int(np.ceil(pooled.size / 100))]
        lo, hi = np.percentile(sub, [0.5, 99.5])
        rad = fit_normalisation(frames, mask=m, max_pixels=100, margin=0.0)
        assert (rad.lo, rad.hi) == (float(lo), float(hi))
    with pytest.raises(ValueError, match="usable pixels"):
        fit_normalisation([frames[0], frames[1][:-1]])
