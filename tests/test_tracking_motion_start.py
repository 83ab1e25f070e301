"""Rotation-first start of a new keyframe (tracking/motion_start.py): the rotation fitted to the flow
from a keyframe with known depth, the camera centre held."""
import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp, se3_inv
from tomgs_recon.tracking.ba import BAOptions
from tomgs_recon.tracking.motion_start import camera_centre, hold_centre, rotation_pose
from tomgs_recon.tracking.projective import projective_transform

H, W = 32, 40
INTR = torch.tensor([40.0, 40.0, 19.5, 15.5], dtype=torch.float64)


def _angle(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _flow(pose_kf, disp, pose):
    coords, valid = projective_transform(torch.stack([pose_kf, pose]), torch.stack([disp, disp]), INTR,
                                         torch.tensor([0]), torch.tensor([1]))
    return coords[0], valid[0].to(torch.float64)


def test_the_rotation_of_a_pan_is_recovered_and_the_centre_kept():
    rng = np.random.default_rng(0)
    disp = torch.from_numpy(rng.uniform(0.2, 1.0, (H, W)))
    kf = se3_exp(torch.tensor([0.1, -0.05, 0.2, 0.02, 0.3, -0.01], dtype=torch.float64))
    # 12 degrees of yaw plus a small pitch, the camera centre 2 cm sideways of the keyframe's
    step = se3_exp(torch.tensor([0.02, 0.0, 0.0, 0.03, np.deg2rad(12.0), 0.0], dtype=torch.float64))
    truth = step @ kf
    target, weight = _flow(kf, disp, truth)
    guess = hold_centre(kf, camera_centre(truth))          # the right centre, the keyframe's rotation
    pose = rotation_pose(kf, disp, guess, INTR, target, weight, BAOptions(robust_delta=None), iters=10)
    assert pose is not None
    assert _angle((pose @ se3_inv(truth))[:3, :3].numpy()) < 0.01
    np.testing.assert_allclose(camera_centre(pose).numpy(), camera_centre(guess).numpy(), atol=1e-9)
    # without the fit the guess is 12 degrees off; a wrong centre leaves a small rotation error only
    assert _angle((guess @ se3_inv(truth))[:3, :3].numpy()) > 11.0
    off = hold_centre(kf, camera_centre(kf))
    pose2 = rotation_pose(kf, disp, off, INTR, target, weight, BAOptions(robust_delta=None), iters=10)
    assert 0.01 < _angle((pose2 @ se3_inv(truth))[:3, :3].numpy()) < 2.0


def test_hold_centre_keeps_the_rotation_and_moves_the_centre():
    pose = se3_exp(torch.tensor([0.3, -0.2, 0.1, 0.2, -0.4, 0.1], dtype=torch.float64))
    c = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    out = hold_centre(pose, c)
    np.testing.assert_allclose(out[:3, :3].numpy(), pose[:3, :3].numpy())
    np.testing.assert_allclose(camera_centre(out).numpy(), c.numpy(), atol=1e-12)
