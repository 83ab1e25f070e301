"""The tracker's own image (tracking/tracking_image.py): invariant to a global gain/offset, not
spoilt by a hot object or a masked region, and a sequence of 8-bit frames that jump in
brightness and contrast from frame to frame tracks as well as the unmodified one."""
import numpy as np
import pytest

from tomgs_recon.tracking.tracking_image import TrackingImageConfig, tracking_image, tracking_images


@pytest.fixture(scope="module")
def raw_frame():
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=2, width=160, height=128, motion="smooth", seed=0))
    return s.raw[1]


def test_tracking_image_is_invariant_to_a_global_gain_and_offset(raw_frame):
    f = raw_frame.astype(np.float32)
    base = tracking_image(raw_frame)
    assert base.dtype == np.uint8 and base.shape == raw_frame.shape
    assert base.std() > 10                      # the scene's texture is there
    for gain, offset in [(0.8, 20.0), (1.2, -20.0), (3.0, -15000.0), (0.05, 7.0)]:
        other = tracking_image(gain * f + offset)
        diff = np.abs(other.astype(int) - base.astype(int))
        assert diff.max() <= 2 and diff.mean() < 0.1, (gain, offset, diff.max(), diff.mean())
    # the raw counts themselves (the enhanced frames likewise) change by tens of gray levels
    assert np.abs(1.2 * f - 20 - f).mean() > 100


def test_tracking_image_of_8bit_frames_ignores_a_brightness_jump():
    """8-bit AGC footage: the same frame at another gain/offset (unclipped) gives the same image."""
    rng = np.random.default_rng(0)
    import cv2
    img = cv2.GaussianBlur(rng.normal(0, 1, (128, 160)).astype(np.float32), (0, 0), 2.0)
    img8 = np.clip(110 + 40 * img / img.std(), 0, 255).round().astype(np.uint8)
    jumped = np.clip(np.rint(1.15 * img8.astype(np.float32) - 13), 0, 255).astype(np.uint8)
    a, b = tracking_image(img8), tracking_image(jumped)
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 1.5
    assert np.abs(img8.astype(int) - jumped.astype(int)).mean() > 2


def test_hot_object_leaves_the_rest_of_the_frame_textured(raw_frame):
    """A hot object (+2000 counts, far above the scene range) changes the image near it only;
    a global stretch would leave the rest in a few gray levels."""
    f = raw_frame.astype(np.float32)
    hot = f.copy()
    yy, xx = np.mgrid[0:128, 0:160]
    disc = (yy - 64) ** 2 + (xx - 40) ** 2 < 15 ** 2
    hot[disc] += 2000
    a, b = tracking_image(f), tracking_image(hot)
    far = ((yy - 64) ** 2 + (xx - 40) ** 2) > 40 ** 2
    diff = np.abs(a.astype(int) - b.astype(int))[far]
    assert diff.mean() < 1.0 and np.percentile(diff, 99) < 0.2 * a[far].std(), (diff.mean(), np.percentile(diff, 99))
    assert b[far].std() > 0.8 * a[far].std()
    stretched = (hot - hot.min()) / (hot.max() - hot.min()) * 255
    assert stretched[far].std() < 0.25 * b[far].std()    # what a global tone mapping leaves


def test_masked_region_is_left_out_of_the_local_statistics(raw_frame):
    """A static mask (a vehicle hood): whatever the masked pixels hold, the image outside the
    mask is the same, and the masked pixels are mid-gray."""
    f = raw_frame.astype(np.float32)
    mask = np.ones(f.shape, np.uint8)
    mask[96:] = 0
    hood = f.copy()
    hood[96:] = f.max() + 3000
    a, b = tracking_image(f, mask=mask), tracking_image(hood, mask=mask)
    assert np.array_equal(a, b)
    assert (a[96:] == 128).all()
    plain = tracking_image(hood)                          # without the mask the hood's edge shows
    assert np.abs(plain[80:96].astype(int) - a[80:96]).mean() > 3


def test_constant_frame_gives_a_flat_image():
    out = tracking_images([np.full((64, 80), 7000, np.uint16), np.zeros((64, 80), np.uint8)])
    assert out.shape == (2, 64, 80) and (out == 128).all()


def test_flat_noise_is_not_raised_to_scene_contrast(raw_frame):
    """A frame of pure sensor noise next to textured scene: the noise stays well below the
    scene's normalised contrast (the floor on the local contrast)."""
    rng = np.random.default_rng(1)
    f = raw_frame.astype(np.float32).copy()
    f[:, 80:] = 7000 + rng.normal(0, 0.9, (128, 80))
    out = tracking_image(f, TrackingImageConfig()).astype(np.float32)
    assert out[:, 90:].std() < 0.5 * out[:, :70].std()


def _jitter(frames: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = rng.uniform(0.8, 1.2, len(frames))
    o = rng.uniform(-20, 20, len(frames))
    return np.clip(np.rint(frames * g[:, None, None] + o[:, None, None]), 0, 255).astype(np.uint8)


def test_random_per_frame_gain_and_offset_tracks_within_1_5x_of_the_unmodified_ate():
    """8-bit frames with a random gain 0.8-1.2 and offset +-20 gray levels each, through what
    ``tomgs track`` does with 8-bit inputs (scene-based NUC, then the tracking image): over three
    draws the worst ATE stays within 1.5x of the unmodified sequence's (measured 0.96-0.98x; on
    the 8-bit frames themselves 1.0-1.66x)."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
    from tomgs_recon.evaluation.ate import ate
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence
    s = simulate_sequence(SimConfig(frames=40, width=320, height=256, motion="smooth", seed=1))
    frames8 = np.stack(enhance_sequence(list(s.raw)))

    def run(frames):
        pattern, _ = estimate_fixed_pattern(list(frames), NUCConfig())
        images = tracking_images([apply_fixed_pattern(f, pattern) for f in frames])
        r = track_sequence(images, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
        assert np.isfinite(r.T_cw).all()
        return ate(camera_to_world(r.T_cw)[:, :3, 3], s.T_wc[:, :3, 3]).rmse

    base = run(frames8)
    path = np.linalg.norm(np.diff(s.T_wc[:, :3, 3], axis=0), axis=1).sum()
    assert base < 0.03 * path
    ratios = []
    for seed in (100, 101, 102):
        jumped = _jitter(frames8, seed)
        assert np.abs(np.diff(jumped.reshape(40, -1).mean(1))).max() > 10   # brightness really jumps
        ratios.append(run(jumped) / base)
    assert max(ratios) <= 1.5, ratios
