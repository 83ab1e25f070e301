"""A new keyframe's start disparity carried from the newest keyframe (projective.warp_disparity)."""
import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.projective import warp_disparity

H, W = 32, 40
INTR = torch.tensor([25.0, 25.0, 19.5, 15.5], dtype=torch.float64)


def _rays():
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(x - 19.5) / 25.0, (y - 15.5) / 25.0, np.ones_like(x)], -1)


def test_forward_motion_towards_a_wall_raises_its_disparity_everywhere():
    d_i = torch.full((H, W), 0.5, dtype=torch.float64)          # wall 2 m ahead
    pose_j = se3_exp(torch.tensor([[0.0, 0.0, -0.5, 0.0, 0.0, 0.0]], dtype=torch.float64))[0]   # 0.5 m closer
    d_j = warp_disparity(torch.eye(4, dtype=torch.float64), d_i, pose_j, INTR)
    assert d_j is not None
    np.testing.assert_allclose(d_j.numpy(), 1.0 / 1.5, rtol=1e-9)


def test_a_yawed_camera_sees_the_wall_slanted_and_new_cells_are_filled():
    Z0, yaw = 1.2, np.deg2rad(12.0)
    d_i = torch.full((H, W), 1.0 / Z0, dtype=torch.float64)
    pose_j = se3_exp(torch.tensor([[0.0, 0.0, 0.0, 0.0, yaw, 0.0]], dtype=torch.float64))[0]
    d_j = warp_disparity(torch.eye(4, dtype=torch.float64), d_i, pose_j, INTR, fill="nearest").numpy()
    d_m = warp_disparity(torch.eye(4, dtype=torch.float64), d_i, pose_j, INTR, fill="median").numpy()
    R = pose_j[:3, :3].numpy()                                  # X_j = R X_i
    X_i = _rays() @ R                                           # R^T r_j, per cell of j
    truth = X_i[..., 2] / Z0                                    # disparity of the wall z_i = Z0 along r_j
    u_i = 25.0 * X_i[..., 0] / X_i[..., 2] + 19.5
    seen = (u_i >= 1) & (u_i <= W - 2)                          # cells of j that i saw (one cell margin)
    assert 0.5 < seen.mean() < 0.95
    assert truth.max() - truth.min() > 0.1 * truth.mean()       # slanted: a flat start is off by > 10 %
    np.testing.assert_allclose(d_j[seen], truth[seen], rtol=0.03)
    # median fill: the carried cells as above, the few that no carried cell hit hold the median
    med = np.median(d_m[np.isclose(d_m, truth, rtol=0.03)])
    carried = np.isclose(d_m[seen], truth[seen], rtol=0.03)
    assert carried.mean() > 0.8
    np.testing.assert_allclose(d_m[seen][~carried], med, rtol=0.03)
    # nearest fill: cells that entered the view copy the nearest carried cell of their row
    new = (u_i < 0) | (u_i > W - 1)
    assert new.any()
    np.testing.assert_allclose(d_m[(u_i < -1) | (u_i > W)], med, rtol=0.03)    # one cell inside the band
    for r in range(H):
        cols = np.flatnonzero(new[r])
        if len(cols):      # the band is at one border: its nearest carried cell is just beside it
            edge = cols[-1] + 1 if cols[0] == 0 else cols[0] - 1
            np.testing.assert_allclose(d_j[r, cols], d_j[r, edge], rtol=0.03)


def test_no_overlap_gives_none():
    d_i = torch.full((H, W), 0.5, dtype=torch.float64)
    pose_j = se3_exp(torch.tensor([[0.0, 0.0, 0.0, 0.0, np.pi / 2, 0.0]], dtype=torch.float64))[0]
    assert warp_disparity(torch.eye(4, dtype=torch.float64), d_i, pose_j, INTR) is None
