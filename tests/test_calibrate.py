"""Self-calibration: focal length and radial distortion from a simulated photo set (SfM), at
ingest without a calibration file and as `tomgs calibrate WS`."""
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence
from tomgs_recon.stages import simulate as sim_stage
from tomgs_recon.tracking.self_calibration import SelfCalibConfig, fov_focal, select_frames, self_calibrate

runner = CliRunner()
# a photo set: 24 frames 1 s apart; 320x256 (at 160x128 the simulated scenes give too few SIFT
# features for SfM)
SIM = dict(scene="office", frames=24, width=320, height=256, fps=1.0, seed=2)


@pytest.fixture(scope="module")
def photo_set():
    return simulate_sequence(SimConfig(**SIM, distortion=True))


def test_select_frames_even_and_capped():
    assert select_frames(5, 40) == [0, 1, 2, 3, 4]
    s = select_frames(1000, 40)
    assert len(s) == 40 and s[0] == 0 and s[-1] == 999
    assert np.ptp(np.diff(s)) <= 1
    assert math.isclose(fov_focal(640, 90.0), 320.0)


def test_self_calibration_focal_within_2_percent(photo_set):
    true_f = photo_set.camera.fx
    # start 25 % off (60 deg guess for a 76 deg lens)
    sc = self_calibrate(list(photo_set.raw), None, SelfCalibConfig(fov_deg=60.0))
    assert sc.ok, sc.reason
    assert abs(sc.focal / true_f - 1) <= 0.02, (sc.focal, true_f)
    assert sc.radial[0] < -0.05                      # the simulated barrel distortion (k1 = -0.12)
    assert 0 < sc.residual_px < 1.5
    assert len(sc.registered) >= 0.8 * len(photo_set.raw)


def test_self_calibration_falls_back_to_the_guess_on_noise():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 16000, (128, 160)).astype(np.uint16) for _ in range(6)]
    sc = self_calibrate(frames, None, SelfCalibConfig(fov_deg=50.0))
    assert not sc.ok and sc.reason
    assert math.isclose(sc.focal, fov_focal(160, 50.0)) and sc.radial == []


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib") / "seq"
    sim_stage.run(out, sim_stage.SimulateConfig(sim=SimConfig(**SIM, distortion=True), depth_every=100))
    true = {k: float(v) for k, v in (ln.split(":", 1) for ln in (out / "calib.yaml").read_text().splitlines()
                                      if ln.split(":")[0] in ("fx", "cx", "cy"))}
    (out / "calib.yaml").unlink()
    return out, true


def test_ingest_without_calibration_self_calibrates(sim_folder, tmp_path):
    seq, true = sim_folder
    res = runner.invoke(app, ["ingest", str(seq), str(tmp_path / "ws"), "--resize", "native"])
    assert res.exit_code == 0, res.output
    cam = json.loads((tmp_path / "ws" / "camera.json").read_text())
    rec = cam["original"]["self_calibration"]
    assert rec["self_calibrated"] is True
    assert abs(rec["focal_px"] / true["fx"] - 1) <= 0.02, (rec, true)
    assert rec["residual_px"] > 0 and len(rec["frames_used"]) == SIM["frames"]
    assert len(rec["frames_registered"]) >= 0.8 * SIM["frames"]
    assert cam["original"]["distortion_model"] == "radtan" and cam["original"]["distortion"][0] < 0
    man = json.loads((tmp_path / "ws" / "manifest.json").read_text())
    figs = man["stages"]["ingest"]["figures"]
    assert figs["self_calibrated"] is True and "self-calibrated f=" in figs["calibration"]


def test_calibrate_command_corrects_a_guess(sim_folder, tmp_path):
    seq, true = sim_folder
    ws = tmp_path / "ws"
    res = runner.invoke(app, ["ingest", str(seq), str(ws), "--resize", "native", "--no-self-calib",
                              "--fov-deg", "60"])
    assert res.exit_code == 0, res.output
    before = json.loads((ws / "camera.json").read_text())
    assert before["original"]["self_calibration"]["self_calibrated"] is False
    assert abs(before["fx"] / true["fx"] - 1) > 0.2                # the 60 deg guess is far off
    raw0 = (ws / "raw" / "000000.png").read_bytes()
    res = runner.invoke(app, ["calibrate", str(ws)])
    assert res.exit_code == 0, res.output
    cam = json.loads((ws / "camera.json").read_text())
    rec = cam["original"]["self_calibration"]
    assert rec["self_calibrated"] is True and rec["earlier"]["self_calibrated"] is False
    assert abs(rec["focal_px"] / true["fx"] - 1) <= 0.02, (rec, true)
    assert (ws / "raw" / "000000.png").read_bytes() != raw0        # residual distortion removed from raw/
    res = runner.invoke(app, ["calibrate", str(ws)])                # up to date: skipped
    assert res.exit_code == 0 and "skipped" in res.output.lower(), res.output


def test_feature_images_drop_the_camera_fixed_pattern():
    """Column stripes that stay put while the scene moves are removed before SIFT (their matches
    pull the self-calibrated focal length down), and the images ignore a per-frame gain/offset."""
    from tomgs_recon.tracking.self_calibration import _feature_frames
    rng = np.random.default_rng(3)
    h, w = 96, 128
    stripes = np.tile(rng.normal(0, 40, w), (h, 1))
    import cv2
    scenes = [cv2.GaussianBlur(rng.normal(0, 1, (h, w)), (0, 0), 2.0) * 400 for _ in range(24)]
    frames = [np.clip(7000 + s + stripes, 0, 65535).astype(np.uint16) for s in scenes]
    cfg = SelfCalibConfig()
    local, _, figs = _feature_frames(frames, "local", w, None, cfg)
    plain, _, _ = _feature_frames(frames, "clahe", w, None, cfg)
    assert figs["nuc"] == "applied"

    def stripe_share(imgs):  # variance of the column means common to all frames, relative to the frames'
        a = np.stack([np.asarray(i, np.float32) for i in imgs])
        return float(a.mean(axis=(0, 1)).var() / a.var(axis=(1, 2)).mean())

    from tomgs_recon.tracking.sfm import feature_image
    assert stripe_share([feature_image(f) for f in plain]) > 0.05
    assert stripe_share(local) < 0.2 * stripe_share([feature_image(f) for f in plain])
    bright, _, _ = _feature_frames([np.clip(1.2 * f.astype(np.float32) - 500, 0, 65535).astype(np.uint16)
                                    for f in frames], "local", w, None, cfg)
    assert np.abs(np.asarray(bright[5], np.int16) - np.asarray(local[5], np.int16)).mean() < 1.5
