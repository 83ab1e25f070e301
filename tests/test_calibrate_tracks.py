"""Focal length from long point tracks (tracking/track_calibration.py): KLT follows a known image
motion over many frames, the batched triangulation is exact on exact data, and on a synthetic
forward walk with a little yaw, long tracks bring a model whose focal length is 6 % off back
within 2 % and fix it (the profile rises above the weak-focal threshold)."""
import cv2
import numpy as np
import pytest

from tomgs_recon.tracking.self_calibration import SelfCalibConfig, self_calibrate
from tomgs_recon.tracking.sfm import held_focal_error
from tomgs_recon.tracking.sfm import bundle_adjust
from tomgs_recon.tracking.track_calibration import (TrackCalibConfig, adjust_with_tracks, klt_tracks,
                                                    triangulate_tracks)

pycolmap = pytest.importorskip("pycolmap")

W, H, F = 320, 256, 200.0


def test_klt_tracks_follow_a_known_shift_over_many_frames():
    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.normal(0, 1, (H + 60, W + 120)).astype(np.float32), (0, 0), 2.0)
    n = 20
    shift = np.c_[40 * np.sin(np.linspace(0, np.pi, n)), np.linspace(0, 8, n)]
    frames = []
    for dx, dy in shift:
        M = np.float32([[1, 0, 60 + dx], [0, 1, 30 + dy]])
        crop = cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        frames.append(np.clip(128 + 40 * crop, 0, 255).astype(np.uint8))
    uv, seen = klt_tracks(frames, cfg=TrackCalibConfig(max_corners=300))
    assert len(uv) > 100
    full = seen.all(axis=1)
    assert full.sum() > 50  # most corners stay tracked from the first frame to the last
    moved = uv[full] - uv[full, :1]
    # content moves opposite to the crop window
    err = np.linalg.norm(moved + (shift - shift[0])[None], axis=-1)
    assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.3, np.percentile(err, [50, 95, 100])


def test_triangulate_tracks_is_exact_on_exact_data():
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50), rng.uniform(4, 9, 50)]
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, 0, 3] = np.linspace(-0.5, 0.5, 6)
    T[:, 2, 3] = np.linspace(0, -1, 6)
    pc = np.einsum("nij,tj->tni", T[:, :3, :3], X) + T[None, :, :3, 3]
    xn = pc[..., :2] / pc[..., 2:]
    seen = rng.random((50, 6)) < 0.7
    seen[:, :2] = True
    assert np.abs(triangulate_tracks(xn, seen, T) - X).max() < 1e-8


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _walk(seed=0, n=24):
    """A forward walk down a corridor (walls at x = +-1.2 m, floor and ceiling at y = +-1.3 m, an end
    wall 30 m ahead) with +-14 deg of yaw: every point's projection in every frame (NaN when unseen)."""
    rng = np.random.default_rng(seed)
    m = 3000
    side = rng.integers(0, 5, m)
    z = rng.uniform(1.0, 10.0, m)
    a, b = rng.uniform(-1.2, 1.2, m), rng.uniform(-1.3, 1.3, m)
    pts = np.select([side[:, None] == 0, side[:, None] == 1, side[:, None] == 2, side[:, None] == 3],
                    [np.c_[np.full(m, -1.2), b, z], np.c_[np.full(m, 1.2), b, z], np.c_[a, np.full(m, -1.3), z],
                     np.c_[a, np.full(m, 1.3), z]], np.c_[a * 4, b * 2, np.full(m, 30.0)])
    cam = pycolmap.Camera(camera_id=1, model="RADIAL", width=W, height=H, params=[F, W / 2, H / 2, -0.1, 0.0])
    T = np.tile(np.eye(4), (n, 1, 1))
    uv = np.full((m, n, 2), np.nan)
    for i in range(n):
        R = _rot_y(np.deg2rad(14) * np.sin(i / (n - 1) * np.pi))
        c = np.array([0.15 * np.sin(0.5 * i), 0.0, 0.2 * i])
        T[i, :3, :3], T[i, :3, 3] = R, -R @ c
        pc = pts @ R.T + T[i, :3, 3]
        ok = pc[:, 2] > 0.3
        p = np.asarray(cam.img_from_cam(np.where(ok[:, None], pc, 1.0)), np.float64)
        ok &= (p[:, 0] > 1) & (p[:, 0] < W - 2) & (p[:, 1] > 1) & (p[:, 1] < H - 2)
        uv[ok, i] = p[ok] + rng.normal(0, 0.3, (int(ok.sum()), 2)) - 0.5
    return cam, T, pts, uv


def _model(cam, T, pts, uv, longest: int):
    """A reconstruction whose points are seen in at most ``longest`` consecutive frames each (SIFT's
    short tracks under forward motion)."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="RADIAL", width=W, height=H,
                                                    params=list(cam.params)))
    seen = np.isfinite(uv[..., 0])
    first = np.argmax(seen, axis=1)
    n = uv.shape[1]
    keep = seen & (np.arange(n)[None] < first[:, None] + longest)
    obs = {}
    for i in range(n):
        sel = np.flatnonzero(keep[:, i])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{i:06d}.png", keypoints=uv[sel, i] + 0.5, camera_id=1,
                                                        image_id=i + 1), pycolmap.Rigid3d(T[i, :3, :4]))
        for k, j in enumerate(sel):
            obs.setdefault(int(j), []).append(pycolmap.TrackElement(i + 1, k))
    for j, el in obs.items():
        if len(el) >= 2:
            rec.add_point3D(pts[j], pycolmap.Track(el))
    return rec


def _focal(rec):
    return float(rec.cameras[1].params[0])


def _held_off(rec, multiple):
    """The model re-adjusted with its focal length held ``multiple`` x (the start a wrong SfM basin gives)."""
    out = pycolmap.Reconstruction(rec)
    p = list(out.cameras[1].params)
    p[0] *= multiple
    out.cameras[1].params = p
    bundle_adjust(out, refine_focal=False)
    return out


def test_long_tracks_bring_a_focal_length_6_percent_off_back_within_2_percent():
    cam, T, pts, uv = _walk()
    start = _held_off(_model(cam, T, pts, uv, longest=3), 1.06)  # a consistent model 6 % off
    assert abs(_focal(start) / F - 1.06) < 1e-9
    names = [f"{i:06d}.png" for i in range(uv.shape[1])]
    seen = np.isfinite(uv[..., 0])
    out, figs = adjust_with_tracks(start, names, np.where(seen[..., None], uv, 0.0), seen, TrackCalibConfig())
    assert out is not None and figs["track_frames_median"] > 10
    assert abs(_focal(out) / F - 1) < 0.02, (_focal(out), figs)
    # and the tracks fix it: holding it 5 % off raises the error by more than the weak-focal threshold
    base = held_focal_error(out, 1.0)
    rise = min(100 * (held_focal_error(out, m) / base - 1) for m in (0.95, 1.05))
    assert rise > SelfCalibConfig().min_focal_rise_pct, rise


def test_self_calibration_checks_the_tracks_option():
    frames = [np.zeros((64, 80), np.uint16)] * 6
    with pytest.raises(ValueError, match="tracks"):
        self_calibrate(frames, cfg=SelfCalibConfig(tracks="sometimes"))
