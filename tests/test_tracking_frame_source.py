"""Frames read on demand (tracking/frame_source.py): the tracker gives the same result from a lazy
source as from arrays, never stacks the whole sequence, and holds only a bounded set of frames."""
import weakref

import numpy as np
import pytest

from tomgs_recon.tracking.flow_operator import remove_static_pattern
from tomgs_recon.tracking.frame_source import FrameSource, frame_std, remove_static_pattern_lazy
from tomgs_recon.tracking.tio import TrackerConfig, pool_disparity, track_sequence


def _frames(n=30, h=64, w=80, seed=0):
    rng = np.random.default_rng(seed)
    pattern = rng.normal(0, 6, (h, w))
    return np.stack([np.clip(rng.normal(120, 30, (h, w)) + pattern, 0, 255).astype(np.uint8) for _ in range(n)])


def test_indexing_cache_and_checks():
    a = _frames(12)
    src = FrameSource(len(a), lambda i: a[i], a.shape[1:], np.uint8, cache=3)
    assert src.shape == a.shape and len(src) == 12 and src.ndim == 3
    assert np.array_equal(src[4], a[4]) and np.array_equal(src[-1], a[-1])
    assert np.array_equal(src[2:9:3], a[2:9:3])
    assert np.array_equal(src[np.array([7, 1])], a[[7, 1]])
    assert np.array_equal(src[a.mean((1, 2)) > a.mean()], a[a.mean((1, 2)) > a.mean()])
    assert np.array_equal(np.asarray(src), a)
    assert src.peak_cached == 3                    # never more than ``cache`` frames kept
    loads = src.loads
    src[-1]                                        # the most recent frame comes from the cache
    assert src.loads == loads
    sub = src.subset([5, 0])
    assert len(sub) == 2 and np.array_equal(sub[1], a[0])
    neg = src.map(lambda f: 255 - f)
    assert np.array_equal(neg[3], 255 - a[3])
    assert np.allclose(frame_std(src), frame_std(a))
    with pytest.raises(IndexError):
        src[12]
    bad = FrameSource(2, lambda i: np.zeros((4, 4), np.uint16), (4, 4), np.uint8)
    with pytest.raises(ValueError, match="frame 0"):
        bad[0]


def test_lazy_static_pattern_equals_in_memory_and_reads_only_its_samples():
    a = _frames(30)
    ref, ref_std = remove_static_pattern(a, 4.0, max_samples=10)
    src = FrameSource(len(a), lambda i: a[i], a.shape[1:], np.uint8)
    out, std = remove_static_pattern_lazy(src, 4.0, max_samples=10)
    assert src.loads == 10                         # the sampled frames only, until frames are used
    assert std == ref_std and std > 1.0
    assert np.array_equal(np.asarray(out), ref)
    few, zero = remove_static_pattern_lazy(src.subset(range(5)), 4.0)
    assert zero == 0.0 and len(few) == 5           # too few frames: unchanged, as in memory


def test_pooled_prior_per_frame_equals_batch():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 2, (5, 64, 80)).astype(np.float32)
    p[p < 0.3] = 0
    p[0, :4, :4] = np.nan
    src = FrameSource(len(p), lambda i: p[i], p.shape[1:], np.float32)
    assert np.array_equal(pool_disparity(src, 8, 10), pool_disparity(p, 8, 10))


class _Guarded(FrameSource):
    """A source that fails if anyone stacks more than a filler chunk of it at once."""

    def __array__(self, dtype=None, copy=None):
        raise AssertionError("the whole sequence was materialised")

    def __getitem__(self, key):
        if not isinstance(key, (int, np.integer)):
            assert len(np.arange(len(self))[key]) <= 16, "too many frames stacked at once"
        return super().__getitem__(key)


@pytest.fixture(scope="module")
def seq():
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=40, width=160, height=128, motion="smooth", seed=0))
    return s, np.stack(enhance_sequence(list(s.raw)))


def test_lazy_tracking_equals_arrays_and_holds_few_frames(seq):
    s, imgs = seq
    cfg = TrackerConfig()
    ref = track_sequence(imgs, s.camera, s.timestamps, s.frozen, s.prior_disp, None, cfg)
    live: set[int] = set()
    peak = [0]

    def load(i):   # a fresh array per read, counted while anything holds it
        f = imgs[i].copy()
        live.add(id(f))
        weakref.finalize(f, live.discard, id(f))
        peak[0] = max(peak[0], len(live))
        return f

    src = _Guarded(len(imgs), load, imgs.shape[1:], np.uint8)
    prior = _Guarded(len(imgs), lambda i: s.prior_disp[i], imgs.shape[1:], np.float32)
    got = track_sequence(src, s.camera, s.timestamps, s.frozen, prior, None, cfg)
    assert np.array_equal(got.T_cw, ref.T_cw)
    assert np.array_equal(got.keyframes, ref.keyframes)
    assert np.array_equal(got.kf_depth, ref.kf_depth) and np.array_equal(got.kf_valid, ref.kf_valid)
    assert src.loads <= 4 * len(imgs)              # each frame read a few times, not once per use
    # the pattern-corrected copies are what the tracker keeps; of the frames read, only the
    # cache and the frames being corrected are alive at once
    assert peak[0] <= src.peak_cached + 2 < len(imgs)


def test_track_stage_reads_workspace_frames_lazily(tmp_path):
    """The track stage's frame sources read one frame to learn the size; the tracking image's
    fixed-pattern estimate reads only its samples; a missing frame still fails up front."""
    from tomgs_formats.frames import read_frames
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.errors import MissingArtifactError
    from tomgs_recon.simulate import SimConfig
    from tomgs_recon.stages import enhance, ingest, simulate
    from tomgs_recon.stages.track import TrackConfig, _load, tracking_frames

    simulate.run(tmp_path / "seq", SimConfig(frames=30, width=64, height=48, seed=1, workers=1))
    ws = Workspace(tmp_path / "ws")
    ingest.run(ws, ingest.IngestConfig(input=str(tmp_path / "seq"), resize="native"))
    enhance.run(ws, enhance.EnhanceConfig())
    frames, camera, images, mask = _load(ws)
    assert isinstance(images, FrameSource) and images.shape == (30, 48, 64) and images.loads == 0
    seen = tracking_frames(ws, frames, TrackConfig(), mask, images.shape[1:])
    assert isinstance(seen, FrameSource) and seen.loads == 0
    assert seen[3].dtype == np.uint8 and seen.loads == 1
    ws.enhanced_frame(17).unlink()
    with pytest.raises(MissingArtifactError, match="000017"):
        _load(ws)
    assert len(read_frames(ws)) == 30
