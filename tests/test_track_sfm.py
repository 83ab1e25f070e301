"""Posing without the flow tracker: `tomgs track --method sfm|auto` on a simulated photo set
(frames 1 s apart), unregistered frames listed (never invented), pose import from TUM and COLMAP,
and the held-out rule of the map stage (every 5th frame never trains the map)."""
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.trajectory import read_tum
from tomgs_formats.workspace import Workspace
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.simulate.sequence import SimConfig
from tomgs_recon.stages import simulate as sim_stage
from tomgs_recon.stages.common import heldout_indices, load_trajectory

runner = CliRunner()
N = 24


def cli(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def enhanced_ws(tmp_path_factory):
    """An ingested, enhanced photo set: 24 frames 1 s apart (320x256: SIFT needs the pixels)."""
    root = tmp_path_factory.mktemp("sfm")
    sim_stage.run(root / "seq", sim_stage.SimulateConfig(
        sim=SimConfig(scene="office", frames=N, width=320, height=256, fps=1.0, seed=2), depth_every=100))
    cli("ingest", root / "seq", root / "ws")
    cli("enhance", root / "ws")
    return root


@pytest.fixture(scope="module")
def sfm_ws(enhanced_ws):
    ws = enhanced_ws / "ws_sfm"
    shutil.copytree(enhanced_ws / "ws", ws)
    cli("track", ws)                                         # --method auto (default)
    return ws


def _copy(enhanced_ws, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(enhanced_ws / "ws", ws)
    return ws


def test_auto_picks_sfm_for_a_photo_set_and_poses_it(sfm_ws):
    figs = json.loads((sfm_ws / "manifest.json").read_text())["stages"]["track"]["figures"]
    assert figs["method"] == "sfm" and "1 s apart" in figs["method_reason"]
    assert figs["registered_fraction"] >= 0.9
    t, T_wc = read_tum(sfm_ws / "tracking" / "trajectory.txt")
    t_gt, T_gt = read_tum(sfm_ws / "groundtruth.txt")
    j = np.abs(t_gt[None] - t[:, None]).argmin(axis=1)
    res = ate(T_wc[:, :3, 3], T_gt[j, :3, 3], align="sim3")
    path = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()
    assert res.rmse < 0.02 * path, (res.rmse, path)         # 0.3 % of the path when written
    kf = json.loads((sfm_ws / "tracking" / "keyframes.json").read_text())
    assert [k["index"] for k in kf["keyframes"]] == sorted(set(range(N)) - set(kf["unregistered"]))
    assert len(t) == len(kf["keyframes"]) and kf["method"] == "sfm"
    from tomgs_formats.depthmaps import read_depth
    from tomgs_formats.images import read_image
    d = read_depth(sfm_ws / "tracking" / "depth" / "000003.npy")
    v = read_image(sfm_ws / "tracking" / "depth" / "000003_valid.png") > 127
    assert v.mean() > 0.05 and (d[v] > 0).all() and not (d[~v] > 0).any()


def test_unregistered_frame_is_listed_not_invented(enhanced_ws, tmp_path):
    from tomgs_formats.images import write_png
    ws = _copy(enhanced_ws, tmp_path)
    noise = np.random.default_rng(0).integers(0, 256, (256, 320)).astype(np.uint8)
    write_png(ws / "enhanced" / "000010.png", noise)         # a frame SfM cannot register
    res = cli("track", ws, "--method", "sfm")
    assert "not posed" in res.output
    kf = json.loads((ws / "tracking" / "keyframes.json").read_text())
    assert 10 in kf["unregistered"] and 10 not in [k["index"] for k in kf["keyframes"]]
    t, _ = read_tum(ws / "tracking" / "trajectory.txt")
    frames = json.loads((ws / "frames.json").read_text())["frames"]
    assert not np.isclose(t, frames[10]["timestamp"], atol=1e-3).any()
    _, T_cw = load_trajectory(Workspace(ws))
    assert len(T_cw) == N and np.isnan(T_cw[10]).all() and np.isfinite(T_cw[11]).all()
    assert 10 not in heldout_indices(Workspace(ws))


def test_import_tum_round_trip(enhanced_ws, tmp_path):
    ws = _copy(enhanced_ws, tmp_path)
    cli("track", ws, "--from-tum", ws / "groundtruth.txt")
    t, T_wc = read_tum(ws / "tracking" / "trajectory.txt")
    t_gt, T_gt = read_tum(ws / "groundtruth.txt")
    j = np.abs(t_gt[None] - t[:, None]).argmin(axis=1)
    assert len(t) == N and np.allclose(T_wc, T_gt[j], atol=1e-6)
    figs = json.loads((ws / "manifest.json").read_text())["stages"]["track"]["figures"]
    assert figs["method"] == "import" and figs["triangulated_points"] > 100
    kf = json.loads((ws / "tracking" / "keyframes.json").read_text())
    assert len(kf["keyframes"]) == N and np.mean([k["consistent_fraction"] for k in kf["keyframes"]]) > 0.05


def test_import_colmap_round_trip(enhanced_ws, sfm_ws, tmp_path):
    from tomgs_formats.colmap import read_colmap_model
    model = tmp_path / "model"
    shutil.copytree(sfm_ws / "tracking" / "sparse" / "0", model)
    ws = _copy(enhanced_ws, tmp_path)
    cli("track", ws, "--from-colmap", model)
    m = read_colmap_model(model)
    _, T_cw = load_trajectory(Workspace(ws))
    for name, T in zip(m.names, m.T_cw):
        assert np.allclose(T_cw[int(name.split(".")[0])], T, atol=1e-6)
    kf = json.loads((ws / "tracking" / "keyframes.json").read_text())
    assert kf["method"] == "import" and len(kf["keyframes"]) == len(m.names)


def test_heldout_frames_never_train_the_map(sfm_ws):
    """Every registered frame is an SfM keyframe; every 5th must still be left out of the map."""
    from tomgs_recon.mapping.mapper import MapConfig
    from tomgs_recon.stages import map as map_stage
    ws = Workspace(sfm_ws)
    mc = MapConfig(backend="cpu", init_iterations=5, iters_per_keyframe=1, final_iterations=2,
                   final_coarse_iterations=0, densify_every=1000)
    map_stage.run(ws, map_stage.MapStageConfig(progress=False, mapper=mc))
    doc = json.loads((sfm_ws / "map" / "frames.json").read_text())
    used = set(doc["frames"]) | set(doc["support"]) | set(doc["dropped"])
    assert used and not [i for i in used if i % 5 == 0]
    assert heldout_indices(ws) == [i for i in range(0, N, 5)]


def test_registered_frames_that_observe_no_point_are_left_out(monkeypatch, caplog):
    """A tiny-baseline set can come back "registered" with its points filtered away (4 frames, 2
    points, no observation): such poses rest on nothing and must not be written as posed."""
    import numpy as np
    from tomgs_recon.geometry.camera import PinholeCamera
    from tomgs_recon.stages import posing
    from tomgs_recon.tracking.sfm import SfmConfig, SfmResult

    n = 4
    uv = lambda k: (np.zeros((k, 2)), np.arange(k))  # noqa: E731
    res = SfmResult(np.tile(np.eye(4), (n, 1, 1)), np.array([True, True, True, False]), "PINHOLE",
                    np.zeros(4), np.zeros((40, 3)), np.zeros(40, np.uint8),
                    observations=[uv(40), uv(3), None, None])
    monkeypatch.setattr(posing, "run_sfm", lambda *a, **k: res)
    cam = PinholeCamera(100.0, 100.0, 40.0, 30.0, 80, 60)
    pose = posing.sfm_poses(np.zeros((n, 60, 80), np.uint8), cam, np.ones(n, bool), None, SfmConfig())
    assert pose.posed.tolist() == [True, False, False, False]
    assert "2 registered frames observe fewer than 10 model points" in caplog.text
