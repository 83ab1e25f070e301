"""Synthetic thermal sequences: determinism, geometry, sensor model, FFC, prior, CLI outputs."""
from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import invert_pose, transform_points
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.simulate.layouts import build_scene
from tomgs_recon.simulate.scene import SCENES
from tomgs_recon.simulate.sensor import SensorConfig, fixed_pattern, sensor_frame, temperature_to_counts
from tomgs_recon.simulate.sequence import radtan_distort, radtan_undistort
from tomgs_recon.simulate.texture import fbm3
from tomgs_recon.simulate.trajectory import MOTIONS, camera_path, corridor_path_length

W, H = 160, 128


def small(**kw) -> SimConfig:
    base = dict(frames=24, width=W, height=H, seed=3, keep_temperature=True)
    base.update(kw)
    return SimConfig(**base)


@pytest.fixture(scope="module")
def seq_ffc():
    return simulate_sequence(small(frames=40, ffc=True))


@pytest.fixture(scope="module")
def seq_plain():
    return simulate_sequence(small(frames=24))


# ------------------------------------------------------------------------------------------
def test_contract_shapes_and_types(seq_plain):
    s = seq_plain
    n = 24
    assert s.raw.shape == (n, H, W) and s.raw.dtype == np.uint16
    assert s.depth.shape == (n, H, W) and s.depth.dtype == np.float32
    assert s.prior_disp.shape == (n, H, W) and s.prior_disp.dtype == np.float32
    assert s.T_wc.shape == (n, 4, 4) and s.timestamps.shape == (n,)
    assert s.frozen.shape == (n,) and s.frozen.dtype == bool
    assert (s.camera.width, s.camera.height) == (W, H)
    assert np.all(np.diff(s.timestamps) > 0)
    assert np.allclose(np.diff(s.timestamps), 1 / 30.0, atol=1e-3)
    R = s.T_wc[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # camera y axis points down in the world (z up): the image is upright
    assert np.all(R[:, 2, 1] < -0.8)
    assert np.all(s.depth > 0.2) and np.all(np.isfinite(s.depth))


def test_deterministic_per_seed(seq_plain):
    again = simulate_sequence(small(frames=24, workers=1))   # thread count must not matter either
    for k in ("raw", "depth", "prior_disp", "T_wc", "timestamps", "frozen", "temperature"):
        assert np.array_equal(getattr(seq_plain, k), getattr(again, k)), k
    other = simulate_sequence(small(frames=24, seed=4))
    assert not np.array_equal(other.raw, seq_plain.raw)
    assert not np.allclose(other.T_wc, seq_plain.T_wc)
    assert not np.array_equal(other.prior_disp, seq_plain.prior_disp)


def _reproject(s, i: int, j: int):
    """Pixels of frame i moved into frame j with GT depth, poses and intrinsics."""
    cam = s.camera
    P = transform_points(invert_pose(s.T_wc[j]) @ s.T_wc[i], cam.unproject(s.depth[i].astype(np.float64)))
    uv, z = cam.project(P)
    u, v = uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)
    inside = (u > 1) & (u < cam.width - 2) & (v > 1) & (v < cam.height - 2) & (z > 0)
    zj = cv2.remap(s.depth[j], u, v, cv2.INTER_NEAREST)
    tj = cv2.remap(s.temperature[j], u, v, cv2.INTER_LINEAR)
    return inside, z, zj, tj


@pytest.mark.parametrize("motion", MOTIONS)
def test_geometric_consistency(motion):
    kw = dict(scene="corridor") if motion == "drive" else {}   # drive is a corridor motion
    s = simulate_sequence(small(frames=16, motion=motion, seed=5, **kw))
    i, j = 0, (15 if motion in ("smooth", "revisit") else 2 if motion == "drive" else 4 if motion == "pan" else 8)
    inside, z, zj, tj = _reproject(s, i, j)
    assert inside.mean() > 0.3
    vis = inside & (np.abs(zj - z) < 0.02 * z)
    # depth agrees wherever the point is not occluded/at an edge: almost everywhere
    assert vis.sum() > 0.9 * inside.sum()
    diff = np.abs(tj - s.temperature[i])[vis]
    assert np.median(diff) < 0.01          # K: the same surface point has the same temperature
    assert np.percentile(diff, 80) < 0.1
    # a wrong pose must break it (the check can fail)
    s.T_wc[j, :3, 3] += np.array([0.1, 0.0, 0.0])
    inside2, z2, zj2, tj2 = _reproject(s, i, j)
    vis2 = inside2 & (np.abs(zj2 - z2) < 0.02 * z2)
    assert np.median(np.abs(tj2 - s.temperature[i])[vis2]) > 3 * np.median(diff) + 0.005


@pytest.mark.parametrize("distortion", [False, True])
def test_pixel_convention_matches_camera(seq_plain, distortion):
    """GT depth unprojected with PinholeCamera (OpenCV pixel centres, z-depth) and T_wc lands
    exactly on the room's walls, floor and ceiling: the renderer uses the documented conventions."""
    s = seq_plain if not distortion else simulate_sequence(small(frames=2, distortion=True))
    cam = s.camera
    u, v = cam.pixel_grid()
    x, y = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    if distortion:
        x, y = radtan_undistort(x, y, s.distortion)
    for i in (0, len(s.raw) - 1):
        z = s.depth[i].astype(np.float64)
        P = transform_points(s.T_wc[i], np.stack([x * z, y * z, z], axis=-1))
        lo, hi = s.scene.lo, s.scene.hi
        dist = np.minimum(np.abs(P - lo), np.abs(P - hi)).min(axis=-1)   # to the nearest room plane
        near = dist < 0.02
        assert near.sum() > 0.3 * near.size
        assert np.mean(dist[near] < 1e-3) > 0.95


def test_distortion_renders_through_the_lens():
    """Undistorting the distorted rendering with OpenCV gives the pinhole rendering."""
    a = simulate_sequence(small(frames=2, distortion=True, keep_temperature=True))
    b = simulate_sequence(small(frames=2, distortion=False, keep_temperature=True))
    assert any(a.distortion) and not any(b.distortion)
    assert np.allclose(a.T_wc, b.T_wc)
    K = a.camera.K
    D = np.array(a.distortion)
    m1, m2 = cv2.initUndistortRectifyMap(K, D, None, K, (W, H), cv2.CV_32FC1)
    und = cv2.remap(a.temperature[1], m1, m2, cv2.INTER_LINEAR)
    valid = (m1 > 2) & (m1 < W - 3) & (m2 > 2) & (m2 < H - 3)
    assert valid.mean() > 0.7
    d = np.abs(und - b.temperature[1])[valid]
    assert np.median(d) < 0.02
    assert np.median(np.abs(a.temperature[1] - b.temperature[1])[valid]) > 2 * np.median(d)
    # radtan inverse is exact to high precision
    x = np.linspace(-0.8, 0.8, 101)
    xx, yy = np.meshgrid(x, x * 0.8)
    ux, uy = radtan_undistort(*radtan_distort(xx, yy, a.distortion), a.distortion)
    assert np.abs(ux - xx).max() < 1e-7 and np.abs(uy - yy).max() < 1e-7


def test_ffc_bursts_present_only_with_flag(seq_ffc, seq_plain):
    s = seq_ffc
    assert s.frozen.any() and not s.frozen[0]
    assert len(s.ffc_events) >= 1
    for i in np.nonzero(s.frozen)[0]:
        assert np.array_equal(s.raw[i], s.raw[i - 1])
        assert np.array_equal(s.prior_disp[i], s.prior_disp[i - 1])
    for a, b in s.ffc_events:
        assert s.frozen[a:b + 1].all() and not s.frozen[a - 1]
    # the camera keeps moving during the freeze: poses and depth are the true ones
    i = int(np.nonzero(s.frozen)[0][0])
    assert not np.allclose(s.T_wc[i], s.T_wc[i - 1])
    live = np.nonzero(~s.frozen[1:] & ~s.frozen[:-1])[0] + 1
    assert all(not np.array_equal(s.raw[k], s.raw[k - 1]) for k in live)
    p = seq_plain
    assert not p.frozen.any() and p.ffc_events == []
    assert all(not np.array_equal(p.raw[k], p.raw[k - 1]) for k in range(1, len(p.raw)))


def test_raw_is_14bit_low_contrast(seq_plain):
    r = seq_plain.raw
    assert r.max() <= 16383
    lo, med, hi = np.percentile(r, [1, 50, 99])
    assert 4000 < med < 12000                 # offset of several thousand counts
    assert 100 < hi - lo < 1500               # scene range: a few hundred counts
    # scene structure survives the noise: neighbouring frames are strongly correlated
    a, b = r[0].astype(float), r[1].astype(float)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def test_sensor_fixed_pattern_vignetting_noise():
    cfg = SensorConfig()
    fp = fixed_pattern(H, W, cfg, np.random.default_rng(0))
    flat = np.full((H, W), 20.0, np.float32)
    f1 = sensor_frame(flat, fp, cfg, 0.0, np.random.default_rng(1), 0.7).astype(float)
    f2 = sensor_frame(flat, fp, cfg, 0.0, np.random.default_rng(2), 0.7).astype(float)
    f_late = sensor_frame(flat, fp, cfg, 2.0, np.random.default_rng(1), 0.7).astype(float)
    # column stripes: column means of a flat scene vary far more than noise allows
    col_std = np.std(f1.mean(axis=0))
    assert col_std > 0.7 * cfg.column_sigma and col_std > 5 * cfg.temporal_sigma / np.sqrt(H)
    # temporal noise ~ cfg.temporal_sigma, independent between frames
    assert abs(np.std(f1 - f2) / np.sqrt(2) - cfg.temporal_sigma) < 0.6
    # housing bowl: corners brighter than the centre on a flat scene
    c = f1[H // 2 - 8:H // 2 + 8, W // 2 - 8:W // 2 + 8].mean()
    assert f1[:8, :8].mean() > c + 10 and f1[-8:, -8:].mean() > c + 10
    # offset drift grows with the time since the last FFC
    assert f_late.mean() - f1.mean() > 0.8 * cfg.drift_rate * 2.0
    # vignetting scales the scene signal down at the corners
    hot = np.full((H, W), 40.0, np.float32)
    g = sensor_frame(hot, fp, cfg, 0.0, np.random.default_rng(1), 0.7).astype(float) - f1
    assert g[:8, :8].mean() < 0.97 * g[H // 2 - 8:H // 2 + 8, W // 2 - 8:W // 2 + 8].mean()
    # the radiometric curve is monotonic with the configured slope at 20 degC
    T = np.linspace(0, 60, 61)
    cts = temperature_to_counts(T, 18.0, 7000.0)
    assert np.all(np.diff(cts) > 0) and abs(cts[21] - cts[19] - 36.0) < 1.0


def test_prior_is_affine_in_true_disparity(seq_plain):
    s = seq_plain
    scales, r2s = [], []
    for i in range(len(s.raw)):
        d = (1.0 / s.depth[i]).ravel()
        p = s.prior_disp[i].ravel()
        A = np.stack([d, np.ones_like(d)], axis=1)
        (a, b), *_ = np.linalg.lstsq(A, p, rcond=None)
        res = p - A @ np.array([a, b])
        r2s.append(1 - res.var() / p.var())
        scales.append(a)
        assert a > 0
    assert min(r2s) > 0.85                       # affine up to blur/noise/shape error
    assert max(r2s) < 0.9999                     # ... but not exact: it is a network's guess
    assert np.std(scales) / np.mean(scales) > 0.01   # the scale wanders per frame
    assert np.all(s.prior_disp > 0)


def test_textures_are_multiscale_smooth():
    p = np.stack([np.linspace(0, 4, 4001)] * 3).astype(np.float32)
    n = fbm3(p, octaves=5, seed=1)
    assert 0.5 < n.std() < 2.0
    assert np.abs(np.diff(n)).max() < 0.1        # smooth, not white noise
    lo = fbm3(p, octaves=1, seed=1)
    assert np.abs(np.diff(n)).mean() > 1.5 * np.abs(np.diff(lo)).mean()   # finer octaves add detail


@pytest.mark.parametrize("scene", SCENES)
def test_every_scene_and_motion_has_clearance(scene):
    t = np.arange(0, 8.0, 1 / 30)
    for motion in MOTIONS:
        if (motion == "drive") != (scene == "corridor") and motion in ("drive", "loop"):
            continue            # drive is a corridor motion, loop a room/office one
        for seed in (0, 1, 7):
            sc = build_scene(scene, seed, path_length=corridor_path_length(motion, 8.0))
            T = camera_path(sc, motion, t, seed)
            assert sc.clearance(T[:, :3, 3]).min() > 0.3, (scene, motion, seed)


def test_bad_config_raises():
    with pytest.raises(InputError):
        simulate_sequence(small(scene="castle"))
    with pytest.raises(InputError):
        simulate_sequence(small(motion="warp"))
    with pytest.raises(InputError):
        simulate_sequence(small(frames=1))


def test_speed_sanity():
    t0 = time.perf_counter()
    simulate_sequence(SimConfig(frames=10, width=W, height=H, seed=0))
    dt = time.perf_counter() - t0
    # ~0.05 s/frame unloaded; generous bound for a shared 2-core machine
    assert dt < 20.0


def test_cli_writes_all_files(tmp_path):
    from tomgs_cli.app import app
    from tomgs_formats.calibration import read_calibration
    from tomgs_formats.depthmaps import read_depth
    from tomgs_formats.images import read_image
    from tomgs_formats.trajectory import read_tum

    out = tmp_path / "seq"
    args = ["simulate", str(out), "--frames", "36", "--size", f"{W}x{H}", "--seed", "3", "--ffc",
            "--prior-format", "png16", "--depth-every", "5", "--distortion"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    n = 36
    assert len(list((out / "thermal").glob("*.png"))) == n
    img = read_image(out / "thermal" / "000007.png")
    assert img.dtype == np.uint16 and img.shape == (H, W)
    t = np.loadtxt(out / "times.txt")
    assert t.shape == (n,) and np.all(np.diff(t) > 0)
    tg, T = read_tum(out / "groundtruth.txt")
    assert np.allclose(tg, t, atol=1e-6) and T.shape == (n, 4, 4)
    cal = read_calibration(out / "calib.yaml")
    assert (cal.width, cal.height) == (W, H) and cal.distortion_model == "radtan"
    assert abs(cal.distortion[0]) > 0
    depths = sorted((out / "depth").glob("*.npy"))
    assert [p.stem for p in depths] == [f"{i:06d}" for i in range(0, n, 5)]
    d0 = read_depth(depths[1])
    assert d0.shape == (H, W) and d0.min() > 0
    meta = json.loads((out / "prior" / "meta.json").read_text())
    assert meta["kind"] == "disparity" and meta["metric"] is False and meta["format"] == "png16"
    pr = read_image(out / "prior" / "000003.png").astype(np.float64) / meta["scale"]
    assert pr.shape == (H, W) and pr.min() > 0
    ffc = [ln for ln in (out / "ffc.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(ffc) >= 1
    a, b = (int(v) for v in ffc[0].split())
    assert np.array_equal(read_image(out / "thermal" / f"{a:06d}.png"), read_image(out / "thermal" / f"{a - 1:06d}.png"))
    readme = (out / "README.md").read_text()
    assert "synthetic" in readme.lower() and "tomgs simulate" in readme
    # the in-memory sequence is what was written
    seq = simulate_sequence(SimConfig(frames=n, width=W, height=H, seed=3, ffc=True, distortion=True))
    assert np.array_equal(seq.raw[7], img)
    assert np.allclose(seq.depth[5], d0)
    assert np.abs(seq.prior_disp[3] - pr).max() <= 0.51 / meta["scale"] + 1e-7
    # an equal rerun skips; a non-simulation folder is refused
    res2 = CliRunner().invoke(app, args)
    assert res2.exit_code == 0 and "skipped" in res2.output
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    res3 = CliRunner().invoke(app, ["simulate", str(other), "--frames", "4", "--size", "32x32"])
    assert res3.exit_code == 1 and (other / "notes.txt").exists()


def test_committed_sample_is_what_its_readme_says():
    """samples/room_smooth: small, complete, synthetic, and reproducible by the recorded command."""
    from pathlib import Path

    from tomgs_formats.images import read_image

    root = Path(__file__).resolve().parents[1] / "samples" / "room_smooth"
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    assert total <= 12e6
    readme = (root / "README.md").read_text()
    assert "synthetic" in readme.lower()
    assert "tomgs simulate samples/room_smooth --scene room --motion smooth --frames 80 --size 320x256 " \
           "--seed 0 --prior-format png16 --depth-every 20" in readme
    for name in ("times.txt", "calib.yaml", "groundtruth.txt", "prior/meta.json", "ffc.txt"):
        assert (root / name).is_file(), name
    assert len(list((root / "thermal").glob("*.png"))) == 80
    assert len(list((root / "prior").glob("*.png"))) == 80
    params = json.loads((root / "sim.json").read_text())["params"]["sim"]
    assert (params["scene"], params["width"], params["height"], params["seed"]) == ("room", 320, 256, 0)
    # the first frames do not depend on the sequence length: regenerate three with the recorded
    # sensor (the sample keeps its 116 mK noise; README says so) and compare bits
    sensor = params["sensor"]
    assert "NETD 116 mK" in readme and (sensor["temporal_sigma"], sensor["row_noise_sigma"]) == (2.0, 0.6)
    sensor["ffc_frames"] = tuple(sensor["ffc_frames"])
    seq = simulate_sequence(SimConfig(scene="room", motion="smooth", frames=3, width=320, height=256, seed=0,
                                      sensor=SensorConfig(**sensor)))
    for i in range(3):
        assert np.array_equal(read_image(root / "thermal" / f"{i:06d}.png"), seq.raw[i]), i
    assert np.allclose(np.load(root / "depth" / "000000.npy"), seq.depth[0])


def test_netd_sets_the_temporal_noise(tmp_path):
    """NETD (mK) <-> counts: the default is a Boson-class 50 mK; `--netd-mk` rescales white and
    row noise together, and the measured frame-to-frame noise follows; a negative NETD is refused."""
    from tomgs_cli.app import app

    base = SensorConfig()
    assert abs(base.netd_mk - 50.0) < 0.5
    noisy = base.with_netd(150.0)
    assert abs(noisy.netd_mk - 150.0) < 1e-9
    assert abs(noisy.row_noise_sigma / noisy.temporal_sigma - base.row_noise_sigma / base.temporal_sigma) < 1e-12
    assert base.with_netd(0.0).temporal_sigma == 0.0
    assert abs(base.with_netd(0.0).with_netd(50.0).netd_mk - 50.0) < 1e-9
    with pytest.raises(ValueError, match="-1"):
        base.with_netd(-1.0)
    temp = np.full((H, W), 20.0, np.float32)
    fp = fixed_pattern(H, W, base, np.random.default_rng(0))
    for cfg in (base, noisy):
        g = np.random.default_rng(1)
        f1, f2 = (sensor_frame(temp, fp, cfg, 0.0, g, 0.0).astype(np.float64) for _ in range(2))
        measured = np.std(f1 - f2) / np.sqrt(2) / cfg.counts_per_kelvin * 1000   # mK, incl. quantisation
        assert abs(measured - cfg.netd_mk) < 0.15 * cfg.netd_mk + 6, (measured, cfg.netd_mk)
    out = tmp_path / "seq"
    res = CliRunner().invoke(app, ["simulate", str(out), "--frames", "3", "--size", f"{W}x{H}", "--netd-mk", "120"])
    assert res.exit_code == 0, res.output
    params = json.loads((out / "sim.json").read_text())["params"]["sim"]["sensor"]
    assert abs(SensorConfig(**{**params, "ffc_frames": tuple(params["ffc_frames"])}).netd_mk - 120.0) < 1e-6
    readme = (out / "README.md").read_text()
    assert "NETD 120 mK" in readme and "--netd-mk 120" in readme


def test_loop_motion_is_a_closed_lap_that_repeats():
    """``loop``: every lap repeats the first one's poses (a long sequence revisits its views),
    the walk stays in the scene's free space, moves at walking speed and differs per seed."""
    from tomgs_recon.simulate.trajectory import LOOP_PERIOD_S
    scene = build_scene("office", 2)
    fps = 30.0
    t = np.arange(int(2.5 * LOOP_PERIOD_S * fps)) / fps
    T = camera_path(scene, "loop", t, seed=2)
    lap = int(LOOP_PERIOD_S * fps)
    assert np.allclose(T[:lap], T[lap:2 * lap], atol=1e-9)       # lap 2 = lap 1, pose for pose
    pos = T[:, :3, 3]
    half = np.linalg.norm(pos[: lap // 2] - pos[lap // 2: lap], axis=1)
    assert half.min() > 2.0                                      # a loop, not a back-and-forth
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) * fps
    assert 0.3 < speed.mean() < 0.8
    assert scene.clearance(pos).min() > 0.5
    fwd = T[:, :3, 2]                                            # it turns all the way round
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    assert abs(yaw[lap] - yaw[0]) > 1.9 * np.pi
    other = camera_path(scene, "loop", t, seed=3)
    assert not np.allclose(other[:, :3, 3], pos)
    assert np.array_equal(camera_path(scene, "loop", t, seed=2), T)
    with pytest.raises(InputError, match="loop"):
        small(scene="corridor", motion="loop").validate()
