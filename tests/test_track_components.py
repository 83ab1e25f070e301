"""tomgs track's artifacts when tracking splits into components: trajectory.txt and sparse/0 hold
the main component, components/N/ and sparse/N the others, keyframes.json says which frame is
where, and the readers of map/render/eval see the main component only."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.colmap import read_colmap_model
from tomgs_formats.frames import read_camera
from tomgs_formats.trajectory import read_tum
from tomgs_formats.workspace import Workspace
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.simulate.sequence import SimConfig
from tomgs_recon.stages import simulate as sim_stage
from tomgs_recon.stages import track as track_stage
from tomgs_recon.stages.common import heldout_indices, keyframe_indices, load_trajectory
from tomgs_recon.tracking.tio import TrackResult, frame_components

N = 30


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("comp")
    sim_stage.run(root / "seq", sim_stage.SimulateConfig(
        sim=SimConfig(frames=N, width=64, height=48, seed=1), depth_every=100))
    runner = CliRunner()
    for args in (["ingest", root / "seq", root / "ws"], ["enhance", root / "ws"]):
        res = runner.invoke(app, [str(a) for a in args])
        assert res.exit_code == 0, res.output
    return Workspace(root / "ws")


def _split_result(ws_, frames):
    """A tracker result of two components: frames 0-17 (keyframes 0, 6, 12, 17) and 22-29
    (keyframes 22, 29, another gauge: scale 3), 18-21 lost between them."""
    t, T_wc_gt = read_tum(ws_.root / "groundtruth.txt")
    T_cw = invert_pose(T_wc_gt).copy()
    T_cw[22:, :3, 3] *= 3.0
    kfs = np.array([0, 6, 12, 17, 22, 29])
    kc, fc = frame_components(kfs, np.array([0, 0, 0, 0, 5, 5]), frames)
    cam = read_camera(ws_)
    H, W = cam.height, cam.width
    return TrackResult(T_cw=T_cw, keyframes=kfs, kf_depth=np.full((6, H, W), 2.0, np.float32),
                       kf_valid=np.ones((6, H, W), bool), figures={"restarts": [22], "links": [],
                                                                      "components": 2},
                       failures=[(17, 22, "only 1.0% confident pixels")], kf_component=kc, frame_component=fc)


def test_components_are_written_apart_and_readers_see_the_main_one(ws, monkeypatch):
    monkeypatch.setattr(track_stage, "track_sequence", lambda *a, **k: _split_result(ws, N))
    track_stage.run(ws, track_stage.TrackConfig(method="flow"), force=True)
    t, T_wc = read_tum(ws.trajectory_txt)
    assert len(t) == 18                                      # frames 0-17 only
    t1, T1 = read_tum(ws.component_trajectory(1))
    assert ws.component_trajectory(1) == ws.tracking_dir / "components" / "1" / "trajectory.txt"
    assert len(t1) == 8
    m0, m1 = read_colmap_model(ws.sparse_model_dir(0)), read_colmap_model(ws.sparse_model_dir(1))
    assert len(m0.names) == 18 and len(m1.names) == 8 and m1.names[0] == "000022.png"
    doc = json.loads(ws.keyframes_json.read_text())
    assert [k["index"] for k in doc["keyframes"]] == [0, 6, 12, 17]
    assert [k["index"] for k in doc["other_keyframes"]] == [22, 29]
    assert doc["frame_component"][:18] == [0] * 18 and doc["frame_component"][18:22] == [-1] * 4
    assert doc["frame_component"][22:] == [1] * 8 and doc["unregistered"] == list(range(18, 30))
    assert [c["frames"] for c in doc["components"]] == [18, 8]
    assert doc["components"][1]["trajectory"] == "components/1/trajectory.txt"
    assert doc["components"][1]["model"] == "sparse/1"
    # what map / render / eval read: the main component, other frames without a pose
    assert keyframe_indices(ws) == [0, 6, 12, 17]
    _, T_cw = load_trajectory(ws)
    assert np.isfinite(T_cw[:18]).all() and np.isnan(T_cw[18:]).all()
    assert all(i < 18 for i in heldout_indices(ws))
    # the other component keeps its own gauge (scale 3 here), nothing glued onto the main one
    _, T_gt = read_tum(ws.root / "groundtruth.txt")
    assert np.allclose(T1[:, :3, 3], 3.0 * T_gt[22:, :3, 3], atol=1e-4)
    assert np.allclose(T_wc[:, :3, 3], T_gt[:18, :3, 3], atol=1e-4)


def _relinked_result(ws_, frames):
    """A tracker result whose lost range (frames 12-20) was relocalised: one component of every
    frame, the failures still listed."""
    t, T_wc_gt = read_tum(ws_.root / "groundtruth.txt")
    kfs = np.array([0, 6, 12, 21, 29])
    kc, fc = frame_components(kfs, np.zeros(5, np.int64), frames)
    cam = read_camera(ws_)
    H, W = cam.height, cam.width
    failed = list(range(13, 21))
    return TrackResult(T_cw=invert_pose(T_wc_gt), keyframes=kfs, kf_depth=np.full((5, H, W), 2.0, np.float32),
                       kf_valid=np.ones((5, H, W), bool),
                       figures={"frames": frames, "restarts": [18], "components": 1,
                                "links": [{"frame": 21, "to_frame": 12, "inliers": 40, "scale": 1.0, "rms": 0.1}],
                                "failed_frames": len(failed), "main_component_frames": frames,
                                "unposed_frames": 0},
                       failures=[(12, 20, "only 1.0% confident pixels")], kf_component=kc, frame_component=fc)


def _no_sfm(*a, **k):
    raise AssertionError("sfm must not run")


def test_auto_keeps_a_relinked_flow_result(ws, monkeypatch):
    """8 of 30 frames (27 %) were in a lost range, but relocalisation re-linked them: auto keeps the
    flow tracker's result (no SfM) and reports every frame registered."""
    from tomgs_recon.stages import posing
    monkeypatch.setattr(track_stage, "track_sequence", lambda *a, **k: _relinked_result(ws, N))
    monkeypatch.setattr(posing, "sfm_poses", _no_sfm)
    figs = track_stage.run(ws, track_stage.TrackConfig(method="auto"), force=True).figures
    assert figs["method"] == "flow" and figs["failed_frames"] == 8
    assert figs["registered"] == N and figs["registered_fraction"] == 1.0 and figs["main_fraction"] == 1.0


def test_components_count_as_registered_and_auto_keeps_flow_when_sfm_poses_fewer(ws, monkeypatch):
    """A split result (18 + 8 frames in two components, 4 unposed): 26 registered frames, 18 in the
    main component; auto retries with SfM and keeps the flow result when SfM poses no more."""
    from tomgs_recon.stages import posing
    split = _split_result(ws, N)
    split.figures.update({"frames": N, "failed_frames": 4, "main_component_frames": 18, "unposed_frames": 4})
    monkeypatch.setattr(track_stage, "track_sequence", lambda *a, **k: split)
    figs = track_stage.run(ws, track_stage.TrackConfig(method="flow"), force=True).figures
    assert figs["registered"] == 26 and figs["main_component_frames"] == 18
    assert abs(figs["registered_fraction"] - 26 / N) < 1e-3 and abs(figs["main_fraction"] - 0.6) < 1e-3
    calls = []

    def few(images, *a, **k):
        calls.append(1)
        T = np.full((len(images), 4, 4), np.nan)
        T[:10] = np.eye(4)
        return posing.PoseSet(T, np.zeros((0, 3)), np.zeros(0, np.uint8), [None] * len(images))
    monkeypatch.setattr(posing, "sfm_poses", few)
    figs = track_stage.run(ws, track_stage.TrackConfig(method="auto"), force=True).figures
    assert calls and figs["method"] == "flow" and figs["sfm_registered"] == 10
    assert "kept the flow result" in figs["method_reason"]
    assert len(read_tum(ws.trajectory_txt)[0]) == 18          # the flow tracker's main component
