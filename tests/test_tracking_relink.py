"""Losses, relocalisation and components: a covered lens is re-linked, an unrelated second scene
becomes its own component, a moving object does not break tracking (tiny simulated sequences)."""
from __future__ import annotations

import numpy as np
import pytest

from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.tracking import features as ft
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, frame_components, track_sequence
from tomgs_recon.tracking.tracking_image import tracking_images

W, H = 160, 128


def _images(seq) -> np.ndarray:
    raw = list(seq.raw)
    pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen)
    return tracking_images([apply_fixed_pattern(r, pattern) for r in raw])


def _track(seq, images=None):
    images = _images(seq) if images is None else images
    res = track_sequence(images, seq.camera, seq.timestamps, seq.frozen, None, None, TrackerConfig())
    main = res.frame_component == 0
    return res, ate(camera_to_world(res.T_cw)[main, :3, 3], seq.T_wc[main, :3, 3])


def test_covered_lens_is_relinked_within_1p5x_of_the_unbroken_run():
    base = dict(frames=120, width=W, height=H, seed=0)
    res0, a0 = _track(simulate_sequence(SimConfig(**base)))
    seq = simulate_sequence(SimConfig(**base, blank=(40, 26)))
    res, a = _track(seq)
    assert res0.figures["restarts"] == [] and res0.figures["components"] == 1
    assert res.failures and res.figures["restarts"], "the covered lens must be detected as a loss"
    links = res.figures["links"]
    assert links and all(ln["frame"] > 66 and ln["to_frame"] < 40 for ln in links)
    # the frames after the gap are in the main component, with the frames before it
    assert (res.frame_component[:39] == 0).all() and (res.frame_component[75:] == 0).all()
    assert a.rmse <= 1.5 * a0.rmse, (a.rmse, a0.rmse)


def test_unrelated_second_scene_gives_two_components():
    a = simulate_sequence(SimConfig(frames=40, width=W, height=H, seed=0))
    b = simulate_sequence(SimConfig(frames=40, width=W, height=H, seed=3, scene="office"))
    ia, ib = _images(a), _images(b)
    images = np.concatenate([ia, ib])
    ts = np.r_[a.timestamps, a.timestamps[-1] + 1 / 30 + b.timestamps - b.timestamps[0]]
    res = track_sequence(images, a.camera, ts, None, None, None, TrackerConfig())
    assert res.figures["components"] == 2 and res.figures["links"] == []
    fc = res.frame_component
    assert set(np.unique(fc)) <= {-1, 0, 1}
    first, second = fc[:38], fc[45:]
    assert len(set(first.tolist())) == 1 and len(set(second.tolist())) == 1 and first[0] != second[0]
    # each component on its own is a good trajectory in its own gauge
    for c, seq, sel in ((first[0], a, np.arange(38)), (second[0], b, np.arange(45, 80))):
        m = sel[fc[sel] == c]
        err = ate(camera_to_world(res.T_cw[m])[:, :3, 3], seq.T_wc[m - (0 if seq is a else 40), :3, 3])
        assert err.rmse_percent_of_path < 5.0


def test_moving_object_does_not_break_tracking():
    base = dict(frames=72, width=W, height=H, seed=0)
    _, a0 = _track(simulate_sequence(SimConfig(**base)))
    seq = simulate_sequence(SimConfig(**base, moving_object=True))
    # the object is really in view: a quarter of the frames have it in front of the room
    assert (seq.depth.reshape(72, -1).min(1)[18:54] < 2.3).mean() > 0.5
    res, a = _track(seq)
    assert res.failures == [] and res.figures["restarts"] == [] and res.figures["components"] == 1
    assert a.rmse <= 1.5 * a0.rmse + 0.005, (a.rmse, a0.rmse)


def test_frame_components_rule():
    kf = np.array([0, 4, 8, 12, 20, 24])
    kc, fc = frame_components(kf, np.array([5, 5, 5, 7, 7, 7]), 27)
    assert kc.tolist() == [1, 1, 1, 0, 0, 0] or kc.tolist() == [0, 0, 0, 1, 1, 1]
    assert (fc[9:12] == -1).all() and fc[8] == fc[0] and fc[12] == fc[26] and fc[8] != fc[12]
    kc, fc = frame_components(kf, np.array([9, 9, 9, 9, 2, 2]), 30)    # 13 frames vs 10: by size
    assert kc.tolist() == [0, 0, 0, 0, 1, 1] and fc[0] == 0 and fc[29] == 1 and (fc[13:20] == -1).all()


def test_feature_pose_recovers_a_fast_pan():
    seq = simulate_sequence(SimConfig(frames=8, width=W, height=H, seed=1, motion="pan"))
    im = _images(seq)
    cfg = ft.FeatureConfig()
    T_rel = np.linalg.inv(seq.T_wc[3]) @ seq.T_wc[0]       # camera 0 -> camera 3
    ang = np.degrees(np.arccos((np.trace(T_rel[:3, :3]) - 1) / 2))
    assert ang > 9.0                                        # a large rotation between the views
    est = ft.relative_pose(ft.detect(im[0], cfg), ft.detect(im[3], cfg), None, seq.camera.K, cfg)
    assert est is not None
    dR = est[0][:3, :3].T @ T_rel[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1 * ang


def test_apply_sim3_moves_cameras_with_the_world():
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, 3] = rng.normal(size=(3, 3))
    s, R = 2.5, ft.cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    t = np.array([1.0, 2.0, -1.0])
    X = rng.normal(size=(5, 3)) + [0, 0, 4]
    T2 = ft.apply_sim3(T, s, R, t)
    for k in range(3):   # the point seen by camera k keeps its direction, its depth scales by s
        xc = X @ T[k, :3, :3].T + T[k, :3, 3]
        xc2 = (s * X @ R.T + t) @ T2[k, :3, :3].T + T2[k, :3, 3]
        assert np.allclose(xc2, s * xc)


@pytest.mark.parametrize("motion", ["pan", "revisit"])
def test_new_motions_are_what_they_claim(motion):
    seq = simulate_sequence(SimConfig(frames=60, width=64, height=48, seed=0, motion=motion))
    R = seq.T_wc[:, :3, :3]
    rate = np.array([np.degrees(np.arccos(np.clip((np.trace(R[i].T @ R[i + 1]) - 1) / 2, -1, 1)))
                     for i in range(59)]) * 30
    if motion == "pan":
        assert rate.min() > 80 and rate.max() > 250
    else:   # out and back: the last pose is the first one
        assert np.linalg.norm(seq.T_wc[0, :3, 3] - seq.T_wc[-1, :3, 3]) < 0.02


def test_feature_pose_starts_keyframes_after_a_wrong_motion_model_guess(monkeypatch):
    """Every motion-model guess off by 45 degrees of yaw (as after a sudden pan): the dense BA from
    it fails, the next start is the feature pose, and the trajectory stays good."""
    import torch

    from tomgs_recon.geometry.lie import se3_exp
    from tomgs_recon.tracking.frontend import Frontend

    seq = simulate_sequence(SimConfig(frames=40, width=W, height=H, seed=0))
    im = _images(seq)
    good = Frontend._motion_model
    kick = se3_exp(torch.tensor([[0.0, 0.0, 0.0, 0.0, np.radians(45.0), 0.0]], dtype=torch.float64))[0]
    monkeypatch.setattr(Frontend, "_motion_model", lambda self: kick @ good(self) if self.g.K > 2 else good(self))
    cfg = TrackerConfig()
    cfg.frontend.flow_init = False
    res = track_sequence(im, seq.camera, seq.timestamps, seq.frozen, None, None, cfg)
    assert len(res.figures["feature_seeds"]) >= 3 and res.failures == []
    a = ate(camera_to_world(res.T_cw)[:, :3, 3], seq.T_wc[:, :3, 3])
    assert a.rmse_percent_of_path < 2.0
