"""The self-calibration's focal-length profile: forward motion leaves the focal length unfixed (the
reprojection error barely rises with it held 5 % off), rotation fixes it. Synthetic
reconstructions with exact projections, so no SfM run is needed."""
import numpy as np
import pytest

from tomgs_recon.tracking.self_calibration import SelfCalibConfig
from tomgs_recon.tracking.sfm import held_focal_error

pycolmap = pytest.importorskip("pycolmap")


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _reconstruction(rotate: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    w, h = 320, 256
    cam = pycolmap.Camera(camera_id=1, model="RADIAL", width=w, height=h, params=[200.0, w / 2, h / 2, -0.1, 0.0])
    pts = np.c_[rng.uniform(-4, 4, 400), rng.uniform(-3, 3, 400), rng.uniform(4, 14, 400)]
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    n = 12
    obs = {}
    for i in range(n):
        R = _rot_y(np.deg2rad(20) * np.sin(i / (n - 1) * np.pi * 2)) if rotate else np.eye(3)
        c = np.array([0.1 * np.sin(i), 0.0, 0.25 * i])              # forward, a little sideways
        t = -R @ c
        pc = pts @ R.T + t
        ok = pc[:, 2] > 0.5
        uv = np.full((len(pts), 2), -1.0)
        uv[ok] = cam.img_from_cam(pc[ok])
        ok &= (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h)
        kp = uv[ok] + rng.normal(0, 0.3, (int(ok.sum()), 2))
        img = pycolmap.Image(name=f"{i}.png", keypoints=kp, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.c_[R, t]))
        for k, j in enumerate(np.flatnonzero(ok)):
            obs.setdefault(int(j), []).append((i + 1, k))
    for j, elems in obs.items():
        if len(elems) >= 3:
            rec.add_point3D(pts[j], pycolmap.Track([pycolmap.TrackElement(a, b) for a, b in elems]))
    return rec


@pytest.mark.parametrize("rotate", [False, True])
def test_focal_profile_flags_forward_motion_only(rotate):
    rec = _reconstruction(rotate)
    base = held_focal_error(rec, 1.0)
    rise = min(100 * (held_focal_error(rec, m) / base - 1) for m in (0.95, 1.05))
    weak = rise < SelfCalibConfig().min_focal_rise_pct
    assert weak == (not rotate), rise
