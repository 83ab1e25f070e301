"""Keyframe verification: descriptor matches that the motion filter's dense flow confirms verify a
candidate whose match count is low (a textured wall close to the lens), chance matches (a covered
lens) do not."""
from __future__ import annotations

import numpy as np

from tomgs_recon.tracking import features as ft


def _flow_grid(h: int, w: int, shift_px: tuple[float, float], rot_deg: float = 0.0):
    """Grid targets of a flow that rotates the image about its centre and shifts it (pixels)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    px, py = (xx + 0.5) * 8 - 0.5, (yy + 0.5) * 8 - 0.5
    c, s = np.cos(np.radians(rot_deg)), np.sin(np.radians(rot_deg))
    cx, cy = 4 * w, 4 * h
    qx = cx + c * (px - cx) - s * (py - cy) + shift_px[0]
    qy = cy + s * (px - cx) + c * (py - cy) + shift_px[1]
    return np.stack([(qx + 0.5) / 8 - 0.5, (qy + 0.5) / 8 - 0.5], -1), (qx, qy)


def _true_end(pa, shift_px, rot_deg, w, h):
    c, s = np.cos(np.radians(rot_deg)), np.sin(np.radians(rot_deg))
    cx, cy = 4 * w, 4 * h
    return np.c_[cx + c * (pa[:, 0] - cx) - s * (pa[:, 1] - cy) + shift_px[0],
                 cy + s * (pa[:, 0] - cx) + c * (pa[:, 1] - cy) + shift_px[1]]


def test_matches_along_the_flow_are_counted_and_chance_matches_are_not():
    rng = np.random.default_rng(0)
    h, w = 32, 40                                       # the grid of 320x256
    shift, rot = (23.0, -4.0), 3.0                      # a pan step: tens of pixels
    target, _ = _flow_grid(h, w, shift, rot)
    conf = np.ones((h, w))
    pa = rng.uniform([10, 10], [310, 246], size=(200, 2))
    real = _true_end(pa, shift, rot, w, h) + rng.normal(0, 1.0, size=(200, 2))   # detector noise ~1 px
    assert ft.count_along_flow(pa, real, target, conf, 6.0) >= 195
    chance = rng.uniform([0, 0], [320, 256], size=(200, 2))   # matches of a covered lens: anywhere
    assert ft.count_along_flow(pa, chance, target, conf, 6.0) <= 3
    # the same matches displaced by a wrong motion (the flow's end points 10 px off) are not counted
    assert ft.count_along_flow(pa, real + [10.0, 0.0], target, conf, 6.0) <= 5
    # cells the flow is not confident about confirm nothing (its zero-flow default there)
    low = conf.copy()
    low[:, : w // 2] = 0.0
    n_half = ft.count_along_flow(pa, real, target, low, 6.0)
    assert int((pa[:, 0] > 8 * (w // 2) + 4).sum()) <= n_half <= int((pa[:, 0] > 8 * (w // 2) - 12).sum())
    assert ft.count_along_flow(pa[:0], real[:0], target, conf, 6.0) == 0




def test_a_close_wall_in_a_fast_pan_is_verified():
    """Corridor pan (~100 deg/s, 30 frames) turning to face a side wall ~1 m away (texture score
    0.48 -> 0.28): the close-wall candidates share 6-14 descriptor matches with their keyframe by
    count, far below the count threshold (36) and as few as a covered lens gets by chance.
    Verified by count alone, no frame after 17 became a keyframe (the filler extrapolated frames
    18-29); with the dense-flow agreement the wall frames become keyframes. (Their rotations carry
    the error of the corridor-view steps before them, 4-6 degrees short per keyframe step, which
    the verification does not change: bench/RESULTS.md.)"""
    from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, track_sequence
    from tomgs_recon.tracking.tracking_image import tracking_images

    seq = simulate_sequence(SimConfig(frames=30, width=320, height=256, seed=1, scene="corridor", motion="pan"))
    raw = list(seq.raw)
    pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen)
    local = tracking_images([apply_fixed_pattern(r, pattern) for r in raw])
    res = track_sequence(local, seq.camera, seq.timestamps, seq.frozen, None, None, TrackerConfig())
    kf = res.keyframes
    assert len(kf[(kf >= 18) & (kf <= 25)]) >= 2, kf       # 19 and 23 when written (none by count alone)
    verified_by_flow = [f for f in res.failures if "along the dense flow" in f[2]]
    assert len(verified_by_flow) == len(res.failures)      # every refusal also had the flow test
