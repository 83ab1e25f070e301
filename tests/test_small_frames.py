"""Small sensors (80x60 Lepton-class frames): sparse features are still found, at the right
places, and such a sequence tracks end to end."""
import cv2
import numpy as np

from tomgs_recon.tracking import features as ft
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence

from test_tracking_sequence import _umeyama_ate


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.float32), (0, 0), 1.5)
    return ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)


def test_features_on_an_80x60_frame_land_where_a_shift_takes_them():
    img = _texture(60, 80)
    moved = cv2.warpAffine(img, np.float32([[1, 0, 2.0], [0, 1, -1.0]]), (80, 60), borderMode=cv2.BORDER_REFLECT)
    cfg = ft.FeatureConfig()
    a, b = ft.detect(img, cfg), ft.detect(moved, cfg)
    assert len(a) >= 30 and len(b) >= 30
    for f in (a, b):
        assert (f.pts >= -0.5).all() and (f.pts[:, 0] <= 79.5).all() and (f.pts[:, 1] <= 59.5).all()
    ia, ib = ft.match(a, b, cfg)
    d = b.pts[ib] - a.pts[ia]
    assert len(ia) >= 10
    assert np.median(np.abs(d - [2.0, -1.0])) < 0.75
    # without the upsampling ORB finds nothing in a frame this small
    assert len(ft.detect(img, ft.FeatureConfig(min_side=0))) == 0


def test_features_at_the_working_size_are_unchanged_by_the_small_frame_rule():
    img = _texture(128, 160, 1)
    a, b = ft.detect(img, ft.FeatureConfig()), ft.detect(img, ft.FeatureConfig(min_side=0))
    assert np.array_equal(a.pts, b.pts) and np.array_equal(a.desc, b.desc)


def test_an_80x60_sequence_tracks_end_to_end():
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=60, width=80, height=60, motion="smooth", seed=2))
    e = np.stack(enhance_sequence(list(s.raw)))
    r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
    assert len(r.keyframes) >= 4 and np.isfinite(r.T_cw).all()
    ref = s.T_wc[:, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert _umeyama_ate(camera_to_world(r.T_cw)[:, :3, 3], ref) < 0.08 * path
