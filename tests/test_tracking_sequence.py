"""End-to-end tracking: a short simulated sequence reaches an ATE bound (Sim(3)-aligned), the
stage writes a COLMAP model pycolmap parses, and untrackable input fails with a clear message."""
import json

import numpy as np
import pytest

from tomgs_recon.errors import TrackingFailure
from tomgs_recon.tracking.flow_operator import DenseFlow, FlowOperatorConfig, pool_to_grid
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence


def _umeyama_ate(est, ref):
    mu_e, mu_r = est.mean(0), ref.mean(0)
    E, R_ = est - mu_e, ref - mu_r
    U, S, Vt = np.linalg.svd(R_.T @ E / len(est))
    D = np.eye(3)
    if np.linalg.det(U @ Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (E ** 2).sum(1).mean()
    aligned = s * est @ R.T + (mu_r - s * R @ mu_e)
    return float(np.sqrt(((aligned - ref) ** 2).sum(1).mean()))


@pytest.fixture(scope="module")
def seq():
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=40, width=160, height=128, motion="smooth", seed=0))
    return s, np.stack(enhance_sequence(list(s.raw)))


def _textured_pair(seed=0, shift=(3.0, -2.0)):
    import cv2
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((64, 80)) * 255).astype(np.float32), (0, 0), 2.0)
    img = ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    return img, cv2.warpAffine(img, M, (80, 64), borderMode=cv2.BORDER_REFLECT)


def test_dis_flow_does_not_depend_on_call_history():
    """OpenCV's DIS reuses the last given initial flow when a call has none: DenseFlow.flow
    always passes one, so a flow equals the one a fresh engine computes."""
    img, moved = _textured_pair()
    other, other2 = _textured_pair(1, (-6.0, 5.0))
    fresh = DenseFlow(FlowOperatorConfig()).flow(img, moved)
    eng = DenseFlow(FlowOperatorConfig())
    eng.flow(other, other2, np.full(other.shape + (2,), 7.0, np.float32))
    assert np.array_equal(eng.flow(img, moved), fresh)


def test_threaded_flow_operator_equals_sequential():
    import torch
    from tomgs_recon.tracking.flow_operator import FlowOperator
    imgs = [_textured_pair(0, (2.0 * k, -1.0 * k))[1] for k in range(4)]
    yy, xx = np.mgrid[0:8, 0:10].astype(np.float32)
    outs = []
    for threads in (1, 2):
        op = FlowOperator(FlowOperatorConfig(threads=threads))
        op.add_frames(list(range(4)), np.stack(imgs))
        ii = torch.tensor([0, 1, 1, 2, 2, 3, 3, 0])
        jj = torch.tensor([1, 0, 2, 1, 3, 2, 0, 3])
        c1 = torch.from_numpy(np.stack([np.stack([xx, yy], -1)] * 8))
        outs.append(op.step(ii, jj, c1))
        assert op.flow_calls == 8
    assert torch.equal(outs[0].target, outs[1].target) and torch.equal(outs[0].weight, outs[1].weight)


def test_global_shift_start_recovers_motion_beyond_dis_reach():
    """DIS from a zero start fails on a 30 px motion (its pyramid reaches ~20 px at this size);
    the phase-correlation start (FlowOperatorConfig.global_init) brings it within reach."""
    import cv2
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur((rng.random((128, 160)) * 255).astype(np.float32), (0, 0), 2.0)
    img = ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)
    dx, dy = 30.0, -17.0
    moved = cv2.warpAffine(img, np.float32([[1, 0, dx], [0, 1, dy]]), (160, 128),
                           borderMode=cv2.BORDER_REFLECT)
    eng = DenseFlow(FlowOperatorConfig())
    a, b = eng.prepare(img), eng.prepare(moved)
    sx, sy, resp = eng.global_shift(a, b)
    assert abs(sx - dx) < 1.5 and abs(sy - dy) < 1.5 and resp > 0.3
    inner = (slice(30, 98), slice(40, 120))      # pixels whose match stays inside both images
    err = np.linalg.norm(eng.robust_flow(a, b)[inner] - (dx, dy), axis=-1)
    assert np.median(err) < 0.5
    init = np.zeros((128, 160, 2), np.float32)
    err_res = np.linalg.norm(eng.residual_flow(a, b, init)[inner] - (dx, dy), axis=-1)
    assert np.median(err_res) < 0.5
    off = DenseFlow(FlowOperatorConfig(global_init=False))
    assert off.shifted_init(a, b, init) is None


def test_tracking_survives_dropped_frames():
    """Ten dropped frames of fast motion (about a quarter of the image): the phase-correlation
    start and the flow-fitted pose retry keep tracking (without both, frames 19-37 are lost)."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=48, width=160, height=128, motion="aggressive", seed=1))
    e = np.stack(enhance_sequence(list(s.raw)))
    keep = np.r_[0:20, 30:48]
    r = track_sequence(e[keep], s.camera, s.timestamps[keep], s.frozen[keep], None, None, TrackerConfig())
    assert not r.failures and np.isfinite(r.T_cw).all()
    ref = s.T_wc[keep, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert _umeyama_ate(camera_to_world(r.T_cw)[:, :3, 3], ref) < 0.08 * path


def _occluder(rng, shape):
    """A smooth warm blob filling the view (a hand or a person right in front of the lens)."""
    import cv2
    b = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), 12)
    return np.clip(200 + 8 * b / b.std() + rng.normal(0, 2, shape), 0, 255).astype(np.uint8)


def test_tracking_restarts_after_a_long_occlusion():
    """16 occluded frames of fast motion: the old map cannot be re-acquired afterwards, so the
    frontend starts a new segment (without restarts the remaining 57 of 80 frames are lost and
    the run fails); the lost range is reported and the new segment is consistent on its own."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    from tomgs_recon.tracking.frontend import texture_score
    s = simulate_sequence(SimConfig(frames=80, width=160, height=128, motion="aggressive", seed=1))
    e = np.stack(enhance_sequence(list(s.raw)))
    rng = np.random.default_rng(0)
    for i in range(24, 40):
        e[i] = _occluder(rng, e[i].shape)
    assert texture_score(e[30]) < 0.5 * texture_score(e[10])
    r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
    assert r.figures["restarts"] and all(t >= 40 for t in r.figures["restarts"])
    (a, b), = r.figures["failure_ranges"]
    assert a <= 24 and 39 <= b <= 50
    assert not set(r.keyframes.tolist()) & set(range(24, 40))
    after = np.arange(b + 1, 80)
    ref = s.T_wc[after, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert _umeyama_ate(camera_to_world(r.T_cw)[after, :3, 3], ref) < 0.1 * path


@pytest.fixture(scope="module")
def tracked(seq):
    s, e = seq
    return track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())


def test_flow_pooling_recovers_a_known_shift():
    rng = np.random.default_rng(0)
    img = (rng.random((64, 80)) * 255).astype(np.float32)
    import cv2
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img = ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)
    M = np.float32([[1, 0, 3.0], [0, 1, -2.0]])
    moved = cv2.warpAffine(img, M, (80, 64), borderMode=cv2.BORDER_REFLECT)
    eng = DenseFlow(FlowOperatorConfig(presmooth=0.0))
    f = eng.flow(eng.prepare(img), eng.prepare(moved))
    conf = eng.confidence(img, moved, f, eng.gradient_magnitude(img, 2.0), None, None, eng.flow(moved, img))
    target, w = pool_to_grid(f, conf, 8, 10)
    yy, xx = np.mgrid[0:8, 0:10]
    inner = (slice(1, 7), slice(1, 9))
    assert np.allclose(target[inner][..., 0] - xx[inner], 3.0 / 8, atol=0.05)
    assert np.allclose(target[inner][..., 1] - yy[inner], -2.0 / 8, atol=0.05)
    assert w[inner].mean() > 0.2


def test_tracking_simulated_sequence_reaches_ate_bound(seq, tracked):
    s, _ = seq
    r = tracked
    assert r.T_cw.shape == (40, 4, 4) and np.isfinite(r.T_cw).all()
    assert len(r.keyframes) >= 3 and r.keyframes[0] == 0
    assert r.keyframes[-1] == 39          # FrontendConfig.final_keyframe: no extrapolated tail
    est = camera_to_world(r.T_cw)[:, :3, 3]
    ref = s.T_wc[:, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    ate = _umeyama_ate(est, ref)
    # a static (identity) trajectory scores ~ the spread of the path; tracking must do far better
    static = _umeyama_ate(np.zeros_like(ref) + 1e-9 * np.random.default_rng(0).random(ref.shape), ref)
    assert ate < 0.08 * path, (ate, path)
    assert ate < 0.3 * static
    assert r.kf_depth.shape == (len(r.keyframes), 128, 160) and r.kf_valid.any()
    assert r.figures["failures"] == 0


def test_keyframe_depth_is_close_to_ground_truth_up_to_scale(seq, tracked):
    s, _ = seq
    r = tracked
    k = len(r.keyframes) // 2
    f = r.keyframes[k]
    d, gt, v = r.kf_depth[k], s.depth[f], r.kf_valid[k]
    scale = np.median(gt[v] / d[v])
    rel = np.abs(scale * d[v] - gt[v]) / gt[v]
    assert np.median(rel) < 0.15


def test_constant_frames_fail_clearly():
    from tomgs_recon.geometry.camera import PinholeCamera
    cam = PinholeCamera(100.0, 100.0, 79.5, 63.5, 160, 128)
    imgs = np.full((10, 128, 160), 77, np.uint8)
    with pytest.raises(TrackingFailure, match="constant"):
        track_sequence(imgs, cam, np.arange(10) * 0.1, None, None, None, TrackerConfig())


def test_textureless_motionless_sequence_fails_clearly():
    from tomgs_recon.geometry.camera import PinholeCamera
    cam = PinholeCamera(100.0, 100.0, 79.5, 63.5, 160, 128)
    rng = np.random.default_rng(1)
    base = np.full((128, 160), 100.0)
    imgs = np.stack([np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8) for _ in range(12)])
    with pytest.raises(TrackingFailure, match="frames 0-11"):
        track_sequence(imgs, cam, np.arange(12) * 0.1, None, None, None, TrackerConfig())


def test_track_stage_writes_outputs_that_pycolmap_parses(seq, tmp_path):
    import pycolmap

    from tomgs_formats import trajectory as traj_io
    from tomgs_formats.frames import FrameRecord, write_camera, write_frames
    from tomgs_formats.images import write_png
    from tomgs_formats.manifest import Manifest
    from tomgs_formats.workspace import Workspace, frame_stem
    from tomgs_recon.stages.track import TrackConfig, run

    s, e = seq
    n = 24
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    write_frames(ws, [FrameRecord(i, f"{frame_stem(i)}.png", float(s.timestamps[i])) for i in range(n)])
    write_camera(ws, s.camera)
    ws.enhanced_dir.mkdir()
    ws.raw_dir.mkdir()
    for i in range(n):
        write_png(ws.enhanced_frame(i), e[i])
        write_png(ws.raw_frame(i), s.raw[i])     # the default tracking image is made from these
    cfg = TrackConfig()
    cfg.tracker.backend.steps1, cfg.tracker.backend.steps2 = 2, 2
    res = run(ws, cfg)
    assert res.figures["keyframes"] >= 2 and res.figures["frames"] == n
    t, T_wc = traj_io.read_tum(ws.trajectory_txt)
    assert len(t) == n and np.allclose(t, s.timestamps[:n])
    rec = pycolmap.Reconstruction(str(ws.sparse_dir))
    assert rec.num_images() == n and rec.num_points3D() > 0
    names = sorted(im.name for im in rec.images.values())
    assert names == [f"{frame_stem(i)}.png" for i in range(n)]
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "PINHOLE" and cam.width == 160
    kf = json.loads(ws.keyframes_json.read_text())["keyframes"]
    assert kf[0]["index"] == 0 and kf[0]["name"] == "000000.png"
    for k in kf:
        assert (ws.tracking_depth_dir / f"{frame_stem(k['index'])}.npy").exists()
        assert (ws.tracking_depth_dir / f"{frame_stem(k['index'])}_valid.png").exists()
    man = Manifest(ws).stage("track")
    assert man["status"] == "done" and "keyframes" in man["figures"] and "failures" in man["figures"]
    # a rerun with unchanged inputs is skipped
    assert run(ws, cfg).skipped
    # the raw frames are the local tracking image's input: without them the stage says so
    import shutil
    from tomgs_recon.errors import MissingArtifactError
    shutil.rmtree(ws.raw_dir)
    ws.raw_dir.mkdir()
    with pytest.raises(MissingArtifactError, match="raw frame 0 missing"):
        run(ws, cfg, force=True)


def test_frozen_frames_are_posed_by_interpolation():
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=48, width=160, height=128, motion="smooth", seed=2, ffc=True))
    assert s.frozen.any()
    e = np.stack(enhance_sequence(list(s.raw)))
    r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
    assert r.T_cw.shape == (48, 4, 4) and np.isfinite(r.T_cw).all()
    assert not set(r.keyframes.tolist()) & set(np.nonzero(s.frozen)[0].tolist())
    assert r.figures["no_info_frames"] == int(s.frozen.sum())
    est = camera_to_world(r.T_cw)[:, :3, 3]
    ref = s.T_wc[:, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert _umeyama_ate(est, ref) < 0.1 * path


def test_grid_intrinsics_follow_each_operators_convention():
    from tomgs_recon.geometry.camera import PinholeCamera
    from tomgs_recon.tracking.tio import grid_intrinsics

    cam = PinholeCamera(400.0, 410.0, 159.5, 127.5, 320, 256)
    fx, fy, cx, cy = grid_intrinsics(cam, "flow").tolist()
    assert (fx, fy) == (50.0, 51.25)
    assert (cx, cy) == ((159.5 + 0.5) / 8 - 0.5, (127.5 + 0.5) / 8 - 0.5)   # cell centred on its 8x8 block
    fx, fy, cx, cy = grid_intrinsics(cam, "droid").tolist()
    assert (fx, cx, cy) == (50.0, 159.5 / 8, 127.5 / 8)                   # DROID: plain K/8


def test_a_clip_too_slow_for_a_second_keyframe_is_posed_from_its_last_frame():
    """12 frames, 3.5 cm and ~1 degree in all: the motion filter never passes its threshold, so the
    sequence's last frame is offered as the second keyframe (without that the run fails with
    "no camera motion could be measured"), and every frame is posed close to the truth."""
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=12, width=128, height=96, seed=1))
    e = np.stack(enhance_sequence(list(s.raw)))
    r = track_sequence(e, s.camera, s.timestamps, s.frozen, None, None, TrackerConfig())
    assert r.keyframes.tolist() == [0, 11] and np.isfinite(r.T_cw).all()
    ref = s.T_wc[:, :3, 3]
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert path < 0.05
    assert _umeyama_ate(camera_to_world(r.T_cw)[:, :3, 3], ref) < 0.1 * path
