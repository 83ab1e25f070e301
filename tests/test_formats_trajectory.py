"""TUM / KITTI / EuRoC trajectory readers and writers."""
import numpy as np
import pytest

from tomgs_formats import trajectory as tj
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import quat_wxyz_to_matrix


def _poses(n=7, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = quat_wxyz_to_matrix(q)
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 3
    return T


def test_tum_round_trip_and_column_order(tmp_path):
    T = _poses()
    t = 1614072170.0 + np.arange(7) * 0.05
    p = tmp_path / "traj.txt"
    tj.write_tum(p, t, T)
    t2, T2 = tj.read_tum(p)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-7)
    # columns: t tx ty tz qx qy qz qw with camera-to-world translation
    row = [float(v) for v in p.read_text().splitlines()[1].split()]
    np.testing.assert_allclose(row[1:4], T[0, :3, 3], atol=1e-7)
    R = quat_wxyz_to_matrix(np.array([row[7], row[4], row[5], row[6]]))
    np.testing.assert_allclose(R, T[0, :3, :3], atol=1e-7)


def test_tum_known_quaternion(tmp_path):
    p = tmp_path / "gt.txt"
    # 90 deg about z: qx qy qz qw = 0 0 sin45 cos45
    s = np.sqrt(0.5)
    p.write_text(f"# comment\n1.5 1 2 3 0 0 {s} {s}\n")
    t, T = tj.read_tum(p)
    assert t.tolist() == [1.5]
    np.testing.assert_allclose(T[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])


def test_kitti_round_trip(tmp_path):
    T = _poses(5, 1)
    p = tmp_path / "poses.txt"
    tj.write_kitti(p, T)
    lines = p.read_text().split("\n")
    assert len(lines[0].split()) == 12
    np.testing.assert_allclose(tj.read_kitti(p), T, atol=1e-7)
    t, T2 = tj.read_groundtruth(p, "auto")
    assert t is None
    np.testing.assert_allclose(T2, T, atol=1e-7)


def test_euroc_ns_and_w_first(tmp_path):
    p = tmp_path / "mocap_easy_gt.csv"
    s = np.sqrt(0.5)
    p.write_text("#t[ns],px,py,pz,qw,qx,qy,qz,vx,vy,vz\n"
                 f"1614072170000000000,1,2,3,{s},{s},0,0,0,0,0\n"
                 f"1614072170050000000,1,2,4,1,0,0,0,0,0,0\n")
    t, T = tj.read_euroc(p)
    np.testing.assert_allclose(t - t[0], [0, 0.05], atol=1e-6)
    assert abs(t[0] - 1614072170.0) < 1e-3
    np.testing.assert_allclose(T[0, :3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)  # 90 deg about x
    np.testing.assert_allclose(T[1, :3, 3], [1, 2, 4])
    assert tj.detect_gt_format(p) == "euroc"
    T5 = _poses(4, 2)
    q = tmp_path / "w.csv"
    tj.write_euroc(q, np.arange(4) * 0.1 + 10, T5)
    t6, T6 = tj.read_groundtruth(q)
    np.testing.assert_allclose(T6, T5, atol=1e-7)
    np.testing.assert_allclose(t6, np.arange(4) * 0.1 + 10, atol=1e-6)


def test_autodetect_and_errors(tmp_path):
    p = tmp_path / "gt.txt"
    tj.write_tum(p, [0.0, 1.0], _poses(2))
    assert tj.detect_gt_format(p) == "tum"
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(InputError, match="bad.txt"):
        tj.read_groundtruth(bad)
    with pytest.raises(InputError, match="unknown ground-truth format"):
        tj.read_groundtruth(p, "xyz")
    with pytest.raises(InputError, match="not found"):
        tj.read_tum(tmp_path / "missing.txt")
