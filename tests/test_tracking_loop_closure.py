"""Loop closure (tracking/loop_closure.py): a revisit closes on the right keyframe pair and lowers
the end-point drift of a drifting tracker, a walk without a revisit adds no loop edge, a wrong
candidate fails verification, and the pose graph removes a chain's drift (tiny sequences)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.tracking import features as ft
from tomgs_recon.tracking import loop_closure as lc
from tomgs_recon.tracking.flow_operator import FlowOperator
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, grid_intrinsics, pool_disparity, track_sequence
from tomgs_recon.tracking.tracking_image import tracking_images

W, H = 160, 128


def _images(seq) -> np.ndarray:
    raw = list(seq.raw)
    pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen)
    return tracking_images([apply_fixed_pattern(r, pattern) for r in raw])


def _end_drift(res) -> float:
    """Distance of the last camera centre from the first, in % of the estimated path."""
    c = camera_to_world(res.T_cw)[:, :3, 3]
    return 100 * float(np.linalg.norm(c[-1] - c[0]) / np.linalg.norm(np.diff(c, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def revisit():
    seq = simulate_sequence(SimConfig(frames=80, width=W, height=H, seed=0, scene="office", motion="revisit"))
    return seq, _images(seq)


def _track(seq, images, loops: bool):
    cfg = TrackerConfig()
    cfg.loop.enabled = loops
    return track_sequence(images, seq.camera, seq.timestamps, seq.frozen, None, None, cfg)


def test_revisit_closes_on_the_right_pair_and_lowers_the_drift(revisit, monkeypatch):
    """Every flow target shifted by 0.2 grid px along the direction of travel between its two
    keyframes (a biased odometry: 15 % end-point drift on a path that ends where it started); the
    verified loops join keyframes that see the same place (ground truth) and the end-point drift
    falls below 8 %."""
    seq, images = revisit
    step = FlowOperator.step

    def biased(self, ii, jj, coords1):
        out = step(self, ii, jj, coords1)
        out.target[..., 0] += 0.2 * torch.sign((jj - ii).to(out.target.dtype))[:, None, None]
        return out

    monkeypatch.setattr(FlowOperator, "step", biased)
    off, on = _track(seq, images, False), _track(seq, images, True)
    assert off.figures["loops"] == [] and _end_drift(off) > 10.0
    loops = on.figures["loops"]
    assert loops and any(lp["frame"] == 79 and lp["to_frame"] == 0 for lp in loops)
    for lp in loops:   # the same place, seen the same way
        Ta, Tb = seq.T_wc[lp["frame"]], seq.T_wc[lp["to_frame"]]
        assert np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) < 0.05
        assert np.trace(Ta[:3, :3].T @ Tb[:3, :3]) > 1 + 2 * np.cos(np.radians(5))
    assert _end_drift(on) < 8.0


def test_a_walk_without_revisit_adds_no_loop_edge():
    seq = simulate_sequence(SimConfig(frames=80, width=W, height=H, seed=1, scene="office", motion="smooth"))
    res = _track(seq, _images(seq), True)
    assert res.figures["loops"] == []
    assert res.figures["failures"] == 0


def _keyframe(seq, images, t, fcfg):
    K = ft.grid_to_pixel_intrinsics(grid_intrinsics(seq.camera).tolist())
    disp = pool_disparity(1.0 / seq.depth[t:t + 1], H // 8, W // 8)[0]
    return ft.detect(images[t], fcfg), disp, K


def test_verification_accepts_the_revisit_and_rejects_a_wrong_candidate(revisit):
    """Ground-truth depths and poses: frames 10 and 69 (the same place) verify with the true
    relative pose; a frame of another room injected as the candidate does not, nor does the true
    pair when the tracked pose is 30 degrees off (more than drift can explain)."""
    seq, images = revisit
    other = simulate_sequence(SimConfig(frames=12, width=W, height=H, seed=3, scene="room", motion="smooth"))
    cfg, fcfg = lc.LoopClosureConfig(), ft.FeatureConfig()
    T_cw = np.linalg.inv(seq.T_wc)

    def verify(i, j, T_ji, second=(seq, images)):
        fi, di, K = _keyframe(seq, images, i, fcfg)
        fj, dj, _ = _keyframe(*second, j, fcfg)
        return lc.verify_pair(fi, di, fj, dj, K, T_ji, path=1.0, step=0.1, fcfg=fcfg, cfg=cfg)

    true_10_69 = T_cw[69] @ seq.T_wc[10]
    ok = verify(10, 69, true_10_69)
    assert ok is not None
    M, info = ok
    s = np.cbrt(np.linalg.det(M[:3, :3]))
    assert abs(np.log(s)) < 0.05 and info["inliers"] >= cfg.min_inliers
    # PnP on 1/8-grid depths at 160x128: about a degree and a few cm at 3.8 m (the dense loop
    # edges of the global BA refine it)
    assert info["rotation_deg"] < 2.0 and np.linalg.norm(M[:3, 3] - true_10_69[:3, 3]) < 0.1
    assert verify(10, 10, np.eye(4), second=(other, _images(other))) is None
    yaw = np.eye(4)
    yaw[:3, :3] = ft.cv2.Rodrigues(np.array([0.0, np.radians(30.0), 0.0]))[0]
    assert verify(10, 69, yaw @ true_10_69) is None


def test_retrieval_ranks_the_revisited_keyframe_first(revisit):
    seq, images = revisit
    cfg = lc.LoopClosureConfig()
    frames = np.arange(0, 80, 6)
    desc = np.stack([lc.global_descriptor(images[t], cfg) for t in frames])
    cands = lc.loop_candidates(desc, frames, np.zeros(len(frames), int), set(), cfg)
    best = {}
    for i, j, _ in cands:
        best.setdefault(j, i)
    # the second half of the walk retraces the first: frame t revisits frame 79 - t
    late = [j for j in best if frames[j] >= 54]
    assert late and all(abs(frames[best[j]] - (79 - frames[j])) <= 6 for j in late)


def _chain(n: int, yaw_bias_deg: float):
    """Poses on a circle (world-to-camera) and odometry measured with a yaw bias per step."""
    T = np.zeros((n, 4, 4))
    for k in range(n):
        a = 2 * np.pi * k / n
        T_wc = np.eye(4)
        T_wc[:3, :3] = ft.cv2.Rodrigues(np.array([0.0, a, 0.0]))[0]
        T_wc[:3, 3] = [np.sin(a), 0.0, np.cos(a)]
        T[k] = np.linalg.inv(T_wc)
    bias = np.eye(4)
    bias[:3, :3] = ft.cv2.Rodrigues(np.array([0.0, np.radians(yaw_bias_deg), 0.0]))[0]
    est = [T[0]]
    for k in range(1, n):
        est.append(bias @ T[k] @ np.linalg.inv(T[k - 1]) @ est[-1])
    return T, np.stack(est)


def test_pose_graph_removes_a_chains_drift_and_drops_an_inconsistent_loop():
    T, est = _chain(16, 0.3)
    cfg = lc.LoopClosureConfig()
    step = float(np.mean(np.linalg.norm(np.diff(np.linalg.inv(est)[:, :3, 3], axis=0), axis=1)))
    true_loops = [(i, j, T[j] @ np.linalg.inv(T[i])) for i, j in [(0, 15), (1, 14)]]
    wrong = np.eye(4)
    wrong[:3, 3] = [0.0, 0.0, 1.0]       # 2.5 keyframe steps off
    wrong_loop = (2, 12, wrong @ T[12] @ np.linalg.inv(T[2]))
    S, kept = lc.correct_poses(est, np.zeros(16, int), true_loops + [wrong_loop], step, cfg)
    assert kept == [0, 1]
    end_before = np.linalg.norm(np.linalg.inv(est[15])[:3, 3] - np.linalg.inv(T[15])[:3, 3])
    Sc = np.linalg.inv(S)
    end_after = np.linalg.norm(Sc[15][:3, 3] - np.linalg.inv(T[15])[:3, 3])
    assert end_before > 0.05 and end_after < 0.25 * end_before


def test_track_cli_switches_loop_closure_off(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import tomgs_recon.stages.track as track_stage
    from tomgs_cli.app import app

    seen = []
    monkeypatch.setattr(track_stage, "run", lambda ws, cfg, force=False: seen.append(cfg))
    monkeypatch.setattr("tomgs_cli.cmd_track.print_result", lambda res: None)
    for args, on in (([], True), (["--no-loop-closure"], False)):
        r = CliRunner().invoke(app, ["track", str(tmp_path / "ws"), *args])
        assert r.exit_code == 0, r.output
        assert seen[-1].tracker.loop.enabled is on
