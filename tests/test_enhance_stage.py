"""Frozen (NUC) frame detection, the enhance stage runner and the `tomgs enhance` CLI."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.frames import FrameRecord, read_frames, write_camera, write_frames
from tomgs_formats.images import read_image, write_png
from tomgs_formats.workspace import Workspace
from tomgs_recon.enhance import detect_frozen, enhance_sequence
from tomgs_recon.enhance.frozen import noise_change, timestamp_gaps
from tomgs_recon.geometry.camera import PinholeCamera

H, W = 128, 160


def _moving(n=40, seed=0, speed=1.5, noise=6.0, drift=3.0, amp=300.0, stop=None):
    """Translating smooth scene + drift + temporal noise; ``stop`` = (a, b) frames without motion."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.normal(0, 1, (H + 40, W + 100)).astype(np.float32), (0, 0), 6)
    big = big / big.std() * amp
    x, out = 0.0, []
    for i in range(n):
        if i and not (stop and stop[0] <= i < stop[1]):
            x += speed
        M = np.float32([[1, 0, -(x % 90)], [0, 1, -20]])  # continuous (sub-pixel) camera motion
        view = cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_LINEAR)
        img = 2500 + view + drift * i + rng.normal(0, noise, (H, W))
        out.append(np.clip(img, 0, 65535).astype(np.uint16))
    return out


def _with_bursts(frames, seed=0):
    """Bit-identical burst (10-13) and a burst re-read with fresh sensor noise (25-28)."""
    rng = np.random.default_rng(seed + 100)
    frames = list(frames)
    truth = np.zeros(len(frames), bool)
    for t in range(10, 14):
        frames[t] = frames[9].copy()
        truth[t] = True
    for t in range(25, 29):
        frames[t] = np.clip(frames[24] + rng.normal(0, 6.0, (H, W)), 0, 65535).astype(np.uint16)
        truth[t] = True
    return frames, truth


# ------------------------------------------------------------------------------------------
# frozen-frame detection
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detects_ffc_bursts_exactly(seed):
    frames, truth = _with_bursts(_moving(seed=seed), seed)
    frozen, gap = detect_frozen(frames, np.arange(40) / 30.0)
    assert np.array_equal(frozen, truth), (np.flatnonzero(frozen), np.flatnonzero(truth))
    assert not gap.any()


@pytest.mark.parametrize("kw", [{}, {"speed": 0.6}, {"stop": (12, 30)}, {"speed": 0.0, "drift": 0.0},
                                {"noise": 1.0, "amp": 80.0}])
def test_no_false_positives_without_bursts(kw):
    frames = _moving(seed=3, **kw)
    frozen, _ = detect_frozen(frames, np.arange(40) / 30.0)
    assert not frozen.any(), np.flatnonzero(frozen)


def test_noise_estimate_tracks_sensor_noise_while_moving():
    a, b = _moving(n=2, noise=6.0, speed=3.0)
    expected = 6.0 * np.sqrt(2) * np.sqrt(2 / np.pi)  # E|d| of the difference of two noisy frames
    assert noise_change(b, a) == pytest.approx(expected, rel=0.25)
    assert noise_change(a, a) == 0.0


def test_timestamp_gaps():
    t = np.arange(20) / 20.0
    t[12:] += 0.3  # six frames dropped before frame 12
    gap = timestamp_gaps(t)
    assert np.flatnonzero(gap).tolist() == [12]
    frozen, gap2 = detect_frozen(_moving(n=20), t)
    assert np.array_equal(gap, gap2) and not frozen.any()


def test_detect_frozen_on_degenerate_input():
    flat = [np.full((16, 16), 5, np.uint16)] * 4
    frozen, gap = detect_frozen(flat, [0, 1, 2, 3])
    assert frozen.tolist() == [False, True, True, True] and not gap.any()
    f1, g1 = detect_frozen([flat[0]], [0.0])
    assert f1.tolist() == [False] and g1.tolist() == [False]
    u8 = [(f // 16).astype(np.uint8) for f in _moving(n=12)]
    f8, _ = detect_frozen(u8, np.arange(12) / 30.0)
    assert f8.dtype == bool and len(f8) == 12
    with pytest.raises(ValueError, match="timestamps"):
        detect_frozen(flat, [0, 1])


def _simulator():
    try:
        from tomgs_recon.simulate import SensorConfig, SimConfig, simulate_sequence
    except ImportError:
        pytest.skip("simulator not available")
    return SensorConfig, SimConfig, simulate_sequence


def test_simulated_ffc_bursts_found_and_clean_sequence_unflagged():
    SensorConfig, SimConfig, simulate_sequence = _simulator()
    sensor = SensorConfig(ffc_first_s=0.4, ffc_interval_s=0.5, ffc_frames=(3, 5))
    sim = simulate_sequence(SimConfig(frames=40, width=96, height=80, ffc=True, seed=1, sensor=sensor))
    assert sim.frozen.sum() >= 3
    frozen, gap = detect_frozen(sim.raw, sim.timestamps)
    assert np.array_equal(frozen, sim.frozen), (np.flatnonzero(frozen), np.flatnonzero(sim.frozen))
    clean = simulate_sequence(SimConfig(frames=40, width=96, height=80, ffc=False, seed=1))
    assert not detect_frozen(clean.raw, clean.timestamps)[0].any()
    # the simulator's drift: sequence-mode Fieldscale flickers less than per-frame Fieldscale
    from tomgs_recon.enhance.quality import temporal_flicker
    f_seq = temporal_flicker(enhance_sequence(list(clean.raw), "fieldscale"))
    f_pf = temporal_flicker(enhance_sequence(list(clean.raw), "fieldscale", per_frame=True))
    assert f_seq < f_pf, (f_seq, f_pf)


# ------------------------------------------------------------------------------------------
# stage + CLI
# ------------------------------------------------------------------------------------------
def _workspace(tmp_path, n=16, u8=False):
    ws = Workspace(tmp_path / "ws")
    frames = _moving(n=n, seed=5)
    for t in (6, 7):
        frames[t] = frames[5].copy()
    times = np.arange(n) / 30.0
    times[12:] += 0.2  # a gap before frame 12
    recs = []
    for i, f in enumerate(frames):
        write_png(ws.raw_frame(i), (f // 16).astype(np.uint8) if u8 else f)
        recs.append(FrameRecord(i, f"{i:06d}.png", float(times[i]), f"src/{i}.png", ["keep_me"] if i == 3 else []))
    write_frames(ws, recs)
    write_camera(ws, PinholeCamera(120.0, 120.0, 79.5, 63.5, W, H))
    return ws


def test_cli_end_to_end(tmp_path):
    ws = _workspace(tmp_path)
    runner = CliRunner()
    res = runner.invoke(app, ["enhance", str(ws.root), "--report"])
    assert res.exit_code == 0, res.output
    out = [read_image(ws.enhanced_frame(i)) for i in range(16)]
    assert all(o.dtype == np.uint8 and o.shape == (H, W) for o in out)
    recs = read_frames(ws)
    assert [r.index for r in recs if r.frozen] == [6, 7]
    assert [r.index for r in recs if "gap_before" in r.flags] == [12]
    assert recs[3].flags == ["keep_me"]
    rep = json.loads(ws.enhance_report_json.read_text())
    assert {"fieldscale", "fieldscale-frame", "shin", "clahe", "minmax", "percentile", "fixed"} <= set(rep["methods"])
    for figs in rep["methods"].values():
        assert {"entropy", "rms_local_contrast", "saturated_pct", "flicker", "ms_per_frame"} <= set(figs)
    sheet = read_image(ws.enhanced_dir / rep["sheet"])
    assert sheet.ndim == 2 and sheet.shape[0] > 7 * 40
    man = json.loads(ws.manifest_json.read_text())["stages"]["enhance"]
    assert man["status"] == "done" and man["figures"]["frozen"] == 2 and man["figures"]["gaps"] == 1
    assert man["figures"]["ms_per_frame"] > 0
    # unchanged -> skipped (rewriting the flags must not invalidate the stage); --force redoes it
    res2 = runner.invoke(app, ["enhance", str(ws.root), "--report"])
    assert res2.exit_code == 0 and "skipped" in res2.output
    mtime = ws.enhanced_frame(0).stat().st_mtime_ns
    res3 = runner.invoke(app, ["enhance", str(ws.root), "--method", "shin", "--three-channel"])
    assert res3.exit_code == 0, res3.output
    img = cv2.imread(str(ws.enhanced_frame(0)), cv2.IMREAD_UNCHANGED)
    assert img.shape == (H, W, 3) and np.array_equal(img[..., 0], img[..., 2])
    assert ws.enhanced_frame(0).stat().st_mtime_ns != mtime
    assert not ws.enhance_report_json.exists()  # the folder is replaced as a whole
    res4 = runner.invoke(app, ["enhance", str(ws.root), "--method", "shin", "--three-channel", "--force"])
    assert res4.exit_code == 0 and "skipped" not in res4.output


def test_cli_options_change_the_output(tmp_path):
    ws = _workspace(tmp_path)
    runner = CliRunner()
    got = {}
    for args in (["--fieldscale-reference", "--t-les", "400"], ["--per-frame", "--no-clahe", "--gamma", "1.0"],
                 []):
        res = runner.invoke(app, ["enhance", str(ws.root), *args])
        assert res.exit_code == 0, res.output
        got[tuple(args)] = read_image(ws.enhanced_frame(10))
    keys = list(got)
    assert not np.array_equal(got[keys[0]], got[keys[2]])
    assert not np.array_equal(got[keys[1]], got[keys[2]])


def test_cli_8bit_workspace_and_errors(tmp_path):
    ws = _workspace(tmp_path, n=8, u8=True)
    runner = CliRunner()
    res = runner.invoke(app, ["enhance", str(ws.root), "--method", "fixed"])
    assert res.exit_code == 0, res.output
    assert read_image(ws.enhanced_frame(7)).dtype == np.uint8
    bad = runner.invoke(app, ["enhance", str(ws.root), "--method", "magic"])
    assert bad.exit_code == 1 and "magic" in bad.output
    missing = runner.invoke(app, ["enhance", str(tmp_path / "nowhere")])
    assert missing.exit_code == 1 and "ingest" in missing.output
    ws.raw_frame(3).unlink()
    gone = runner.invoke(app, ["enhance", str(ws.root), "--force"])
    assert gone.exit_code == 1 and "000003" in gone.output


def test_scene_based_nuc_removes_fixed_pattern_and_spares_static_scenes():
    from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern, highpass

    rng = np.random.default_rng(5)
    H, W, n = 64, 80, 40
    pattern = np.zeros((H, W), np.float32)
    pattern += rng.normal(scale=6.0, size=(1, W)).astype(np.float32)      # column stripes
    pattern += rng.normal(scale=2.0, size=(H, W)).astype(np.float32)      # pixel offsets
    yy, xx = np.mgrid[0:H, 0:W]
    moving = []
    for k in range(n):   # a smooth scene translating across the sensor
        scene = 7000 + 200 * np.sin((xx + 3 * k) / 5.0) * np.cos((yy - 2 * k) / 7.0)
        moving.append(np.clip(scene + pattern + rng.normal(scale=1.0, size=(H, W)), 0, 65535).astype(np.uint16))
    est, figs = estimate_fixed_pattern(moving, NUCConfig())
    assert figs["nuc"] == "applied"
    hp_true = highpass(pattern, NUCConfig().sigma)   # the part a high-pass estimate can see
    corr = np.corrcoef(est.ravel(), hp_true.ravel())[0, 1]
    assert corr > 0.85
    after_img = apply_fixed_pattern(moving[10], est)
    clean = moving[10].astype(np.float32) - pattern
    hp_before = highpass(moving[10].astype(np.float32) - clean, 4.0)     # fine-scale pattern left
    hp_after = highpass(after_img.astype(np.float32) - clean, 4.0)
    assert hp_after.std() < 0.5 * hp_before.std()
    assert after_img.dtype == np.uint16
    # a static camera: the "pattern" would be scene detail -> not applied
    static = [moving[0]] * n
    est, figs = estimate_fixed_pattern(static, NUCConfig())
    assert est is None and figs["nuc"].startswith("not applied")
    # too few frames -> not applied
    est, figs = estimate_fixed_pattern(moving[:5], NUCConfig())
    assert est is None
