"""Self-calibration's subset choice: the pan proxy (cumulative phase-correlation shift) follows a
known image motion, and the rotation subset keeps an even stride plus the frames at both ends of
the panning (focal length is observable from rotation, not from forward motion)."""
import cv2
import numpy as np

from tomgs_recon.tracking.self_calibration import (SelfCalibConfig, candidate_frames, pan_path, rotation_subset,
                                                   select_frames, self_calibrate)


def _panning_frames(n=30, amp=40.0, w=320, h=256, seed=0):
    """Crops of one textured panorama, the crop sliding left and right by ``amp`` px (a pan)."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.normal(0, 1, (h + 40, w + 2 * int(amp) + 40)).astype(np.float32), (0, 0), 2.0)
    x = amp * np.sin(np.linspace(0, 1.5 * np.pi, n))
    y = 5.0 * np.cos(np.linspace(0, np.pi, n))
    frames = []
    for dx, dy in zip(x, y):
        M = np.float32([[1, 0, amp + 20 + dx], [0, 1, 20 + dy]])
        crop = cv2.warpAffine(big, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        frames.append(np.clip(8000 + 300 * crop, 0, 65535).astype(np.uint16))
    return frames, np.c_[x - x[0], y - y[0]]


def test_pan_path_follows_the_image_shift():
    frames, truth = _panning_frames()
    path = pan_path(frames, width=160)
    assert path.shape == truth.shape
    # content moves opposite to the crop window; the pan (x, 40 px) within 3 px after 29 frames; the
    # 10 px drift in y comes in sub-pixel steps, which phase correlation shortens: only its sign is checked
    assert np.abs(path[:, 0] + truth[:, 0]).max() < 3.0, np.c_[path, truth][::5]
    assert path[-1, 1] > 1.0


def test_rotation_subset_keeps_a_stride_and_both_pan_extremes():
    n = 120
    pan = 100 * np.sin(np.linspace(0, 2 * np.pi, n))
    path = np.c_[pan, np.zeros(n)]
    pick = rotation_subset(path, 40, 0.5, gap=2)
    assert len(pick) == 40 and pick == sorted(set(pick))
    assert set(select_frames(n, 20)) <= set(pick)
    extra = sorted(set(pick) - set(select_frames(n, 20)))
    # the 20 added frames lie at the two ends of the pan, 10 at each, no two neighbours
    assert sum(pan[i] > 60 for i in extra) == 10 and sum(pan[i] < -60 for i in extra) == 10
    assert np.diff(pick).min() >= 2
    assert np.abs(pan[pick]).mean() > np.abs(pan[select_frames(n, 40)]).mean() + 10
    # without the gap the extremes are the 10 + 10 frames nearest each end of the pan
    tight = set(rotation_subset(path, 40, 0.5, gap=1)) - set(select_frames(n, 20))
    assert min(abs(pan[i]) for i in tight) > 95
    assert rotation_subset(path, 40, 0.0) == select_frames(n, 40)
    assert rotation_subset(path[:30], 40, 0.5) == list(range(30))


def test_candidates_and_subset_recorded():
    cfg = SelfCalibConfig(max_frames=10, subset="rotation", pool_frames=30, fov_deg=50.0, features="local",
                          profile_step=0.0)
    assert len(candidate_frames(300, cfg)) == 30
    assert candidate_frames(300, SelfCalibConfig(max_frames=10)) == select_frames(300, 10)   # the default
    frames, _ = _panning_frames(n=30, amp=20.0, w=96, h=80)
    sc = self_calibrate(frames, list(range(100, 130)), cfg)
    assert len(sc.frames_used) == 10 and set(sc.frames_used) <= set(range(100, 130))
    assert sc.figures["subset"] == "rotation" and sc.figures["candidates"] == 30
