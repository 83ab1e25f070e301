"""Starting and spacing keyframes in forward motion: the two-view start of a segment
(tracking/two_view.py) recovers a known relative pose and the triangulated disparities from exact
grid flow, refuses pure rotation, and keeps a corridor sequence from settling in the
rotation/translation ambiguity; ``FrontendConfig.max_interval`` shortens the longest keyframe
gap (the redundancy test may still remove a forced keyframe, so it is not a hard bound)."""
import numpy as np

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.two_view import essential_pose

INTR = (40.0, 40.0, 19.5, 15.5)   # grid intrinsics of a 320x256 camera with fx = 320
H, W = 32, 40


def _flow(T21, depth):
    fx, fy, cx, cy = INTR
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    X = np.stack([(xs - cx) / fx * depth, (ys - cy) / fy * depth, depth], -1)
    Y = X @ T21[:3, :3].T + T21[:3, 3]
    return np.stack([fx * Y[..., 0] / Y[..., 2] + cx, fy * Y[..., 1] / Y[..., 2] + cy], -1).astype(np.float32)


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1.0, 6.0, (H, W))
    import torch
    T21 = se3_exp(torch.tensor([0.03, -0.02, -0.12, 0.02, -0.03, 0.01], dtype=torch.float64)).numpy()
    return depth, T21


def test_essential_pose_recovers_relative_pose_and_disparity():
    depth, T21 = _scene()
    med = float(np.median(depth))
    est = essential_pose(_flow(T21, depth), np.ones((H, W), np.float32), INTR, med)
    assert est is not None
    T, disp1, disp2, info = est
    assert np.allclose(T[:3, :3], T21[:3, :3], atol=1e-6)
    t_dir = T21[:3, 3] / np.linalg.norm(T21[:3, 3])
    assert np.allclose(T[:3, 3] / np.linalg.norm(T[:3, 3]), t_dir, atol=1e-4)
    # the scale is fixed by the requested median depth, so the true depth is s x the estimate
    s = float(np.median(depth * disp1))
    assert abs(s - 1.0) < 0.05
    assert np.allclose(disp1 / s, 1.0 / depth, rtol=2e-3)
    assert info["inliers"] > 0.99 and info["parallax_deg"] > 0.5
    assert disp2.shape == (H, W) and np.all(disp2 > 0)


def test_essential_pose_refuses_pure_rotation_and_too_few_cells():
    depth, T21 = _scene(1)
    R_only = T21.copy()
    R_only[:3, 3] = 0.0
    ones = np.ones((H, W), np.float32)
    assert essential_pose(_flow(R_only, depth), ones, INTR, 3.0) is None
    few = np.zeros((H, W), np.float32)
    few[:4, :5] = 1.0
    assert essential_pose(_flow(T21, depth), few, INTR, 3.0) is None


def test_corridor_start_uses_the_two_view_pose():
    """Simulated corridor, smooth forward motion, 160x128: started from the motion model the
    warm-up keeps a wrong translation direction (3.8 % of the path); the essential-matrix start
    gives 1.5 % (project measurement)."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence
    from test_tracking_sequence import _umeyama_ate
    s = simulate_sequence(SimConfig(scene="corridor", frames=80, width=160, height=128, motion="smooth", seed=0))
    e = np.stack(enhance_sequence(list(s.raw)))
    r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
    assert r.figures["two_view_starts"], "the second keyframe was not started from the essential matrix"
    ref = s.T_wc[:, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert _umeyama_ate(camera_to_world(r.T_cw)[:, :3, 3], ref) < 0.025 * path


def test_keyframes_are_at_most_max_interval_apart_in_forward_motion():
    """Corridor, smooth forward motion, 160x128: the mean flow alone leaves gaps of 16 frames
    (ATE 1.6 % of the path); with max_interval 12 none exceeds 12 here (1.3 %, project
    measurement)."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.tio import TrackerConfig, track_sequence
    s = simulate_sequence(SimConfig(scene="corridor", frames=80, width=160, height=128, motion="smooth", seed=0))
    e = np.stack(enhance_sequence(list(s.raw)))
    gaps = {}
    for mi in (12, 0):
        cfg = TrackerConfig()
        cfg.frontend.max_interval = mi
        r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, cfg)
        gaps[mi] = int(np.diff(r.keyframes).max())
    assert gaps[12] <= 12 < gaps[0]
