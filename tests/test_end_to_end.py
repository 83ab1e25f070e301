"""End to end: raw simulated thermal -> every artifact, exports other tools load, reruns that do
no work, and a mapping run killed with SIGKILL that resumes and completes."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData
from typer.testing import CliRunner

from _independent_readers import check_supersplat_header, parse_cameras_bin, parse_images_bin, parse_points_bin
from tomgs_cli.app import app
from tomgs_formats.appearance import read_appearance
from tomgs_formats.images import read_image
from tomgs_formats.manifest import Manifest
from tomgs_formats.workspace import Workspace
from tomgs_recon.stages.pipeline import PipelineConfig, run_pipeline

FAST_MAP = {"mapper.init_iterations": 40, "mapper.iters_per_keyframe": 8, "mapper.final_iterations": 60,
            "mapper.checkpoint_every_iters": 20, "mapper.backend": "cpu", "target": "auto"}   # auto: radiometric


def _overrides(res="160x128"):
    return {"ingest": {"resize": res}, "map": dict(FAST_MAP), "render": {"backend": "cpu"},
            "mesh": {"backend": "cpu"}}


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "seq"
    r = CliRunner().invoke(app, ["simulate", str(out), "--frames", "36", "--size", "160x128", "--seed", "3"])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def done_ws(seq, tmp_path_factory) -> Workspace:
    ws = Workspace(tmp_path_factory.mktemp("ws") / "ws")
    results = run_pipeline(ws, PipelineConfig(input=str(seq), mesh=True, overrides=_overrides()))
    assert [r.name for r in results] == ["ingest", "enhance", "depth", "track", "map", "render", "eval", "mesh"]
    assert not any(r.skipped for r in results)
    return ws


def test_every_artifact_present_and_well_formed(done_ws):
    ws = done_ws
    frames = json.loads(ws.frames_json.read_text())["frames"]
    n = len(frames)
    assert n == 36
    cam = json.loads(ws.camera_json.read_text())
    assert (cam["width"], cam["height"]) == (160, 128)
    assert len(list(ws.raw_dir.glob("*.png"))) == n
    assert len(list(ws.enhanced_dir.glob("[0-9]*.png"))) == n
    assert len(list(ws.priors_dir.glob("*.npy"))) == n
    assert json.loads(ws.priors_meta_json.read_text())["kind"] == "disparity"
    traj = np.loadtxt(ws.trajectory_txt)
    assert traj.shape == (n, 8) and np.all(np.diff(traj[:, 0]) > 0)
    kfs = json.loads(ws.keyframes_json.read_text())["keyframes"]
    assert len(kfs) >= 2
    for k in kfs:
        d = np.load(ws.tracking_depth_dir / f"{k['index']:06d}.npy")
        assert d.shape == (128, 160) and np.isfinite(d).all()
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in ws.sparse_dir.iterdir()}
    assert len(list(ws.proxy_depth_dir.glob("*.npy"))) >= 1
    ply = PlyData.read(str(ws.splats_ply))
    assert ply["vertex"].count > 100
    renders = sorted(ws.renders_dir.glob("*.png"))
    assert renders and all((ws.enhanced_dir / r.name).exists() for r in renders)
    assert len(list(ws.renders_depth_dir.glob("*.npy"))) == len(renders)
    # appearance grids of the mapping keyframes; held-out renders with them, canonical ones beside
    app = read_appearance(ws.appearance_npz)
    used = json.loads((ws.map_dir / "frames.json").read_text())["frames"]
    assert app.frames.tolist() == used and app.grids.shape[:2] == (len(used), 2)
    assert (app.width, app.height) == (160, 128) and np.abs(app.grids).max() > 0
    canon = sorted((ws.renders_dir / "canonical").glob("*.png"))
    assert [c.name for c in canon] == [r.name for r in renders]
    m = json.loads(ws.metrics_json.read_text())
    # 16-bit input: a radiometric map; the map alone scored in its own tone map, counts and kelvin
    assert json.loads(ws.radiometry_json.read_text())["target"] == "radiometric" and m["map_target"] == "radiometric"
    assert 10.0 < m["psnr_ply"] < 60.0 and m["psnr_ply_min"] <= m["psnr_ply"]
    assert 0.0 < m["radiometric_mae_counts"] < 50.0
    rad = sorted(ws.renders_radiometric_dir.glob("*.png"))
    assert [r.name for r in rad] == [r.name for r in renders] and read_image(rad[0]).dtype == np.uint16
    assert "PSNR PLY" in (ws.eval_dir / "metrics.md").read_text()
    assert m["ate_n"] == n and m["ate_rmse_percent_path"] < 10.0      # tiny, fast settings: loose bound
    assert 10.0 < m["psnr"] < 60.0 and 0.0 < m["ssim"] <= 1.0
    assert str(m["lpips"]).startswith("unavailable")
    for f in ("metrics.md", "per_frame.csv", "trajectory_top.png", "ate_over_time.png", "contact_sheet.png"):
        assert (ws.eval_dir / f).exists(), f
    # the contact sheet shows render / held-out frame / error rows, one per sampled held-out view
    sheet = read_image(ws.eval_dir / "contact_sheet.png")
    rows = min(6, len(renders))
    assert sheet.shape[0] >= rows * 128 and sheet.shape[1] >= 3 * 160
    assert sheet.std() > 10 and (sheet > 100).mean() > 0.05          # not blank
    assert ws.mesh_ply.exists()
    assert PlyData.read(str(ws.mesh_ply))["face"].count > 0
    man = Manifest(ws).load()["stages"]
    assert all(man[s]["status"] == "done" for s in ("ingest", "enhance", "depth", "track", "map", "render", "eval", "mesh"))


def test_rerun_does_no_work(done_ws, seq):
    before = Manifest(done_ws).load()["stages"]
    results = run_pipeline(done_ws, PipelineConfig(input=str(seq), mesh=True, overrides=_overrides()))
    assert all(res.skipped for res in results), [(res.name, res.skipped) for res in results]
    after = Manifest(done_ws).load()["stages"]
    assert all(before[s]["finished"] == after[s]["finished"] for s in before)


def test_export_colmap_loads_in_independent_reader(done_ws, tmp_path):
    out = tmp_path / "colmap_ds"
    r = CliRunner().invoke(app, ["export", str(done_ws.root), "colmap", str(out)])
    assert r.exit_code == 0, r.output
    cams = parse_cameras_bin(out / "sparse" / "0" / "cameras.bin")
    imgs = parse_images_bin(out / "sparse" / "0" / "images.bin")
    pts = parse_points_bin(out / "sparse" / "0" / "points3D.bin")
    (w, h, params), = cams.values()
    assert (w, h) == (160, 128) and params[0] > 0
    names = sorted(v[3] for v in imgs.values())
    assert len(names) == 36 and len(pts) > 0
    import cv2
    for nm in names[:3]:
        im = cv2.imread(str(out / "images" / nm), cv2.IMREAD_UNCHANGED)
        assert im.shape == (128, 160, 3) and im.dtype == np.uint8


def test_export_ply_passes_supersplat_rules(done_ws, tmp_path):
    from _independent_readers import graphdeco_style_load
    from tomgs_formats.splat_ply import read_splat_ply

    extra = sorted(read_splat_ply(done_ws.splats_ply)["extra"])
    for layout, nprops, sh in (("full", 62, 3), ("dc", 14, 0)):
        p = tmp_path / f"s_{layout}.ply"
        args = ["export", str(done_ws.root), "ply", str(p), "--layout", layout, "--colormap", "inferno"]
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 0, r.output
        info = check_supersplat_header(p)
        assert len(info["props"]) == nprops + len(extra) and sorted(info["props"][nprops:]) == extra
        assert info["n"] == PlyData.read(str(p))["vertex"].count == len(graphdeco_style_load(p, sh)["xyz"])
    r = CliRunner().invoke(app, ["export", str(done_ws.root), "traj", str(tmp_path / "t.kitti"), "--format", "kitti"])
    assert r.exit_code == 0, r.output
    assert np.loadtxt(tmp_path / "t.kitti").shape == (36, 12)


def test_killed_mapping_resumes_and_completes(done_ws, tmp_path):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(done_ws.root, ws.root)
    for p in (ws.map_dir, ws.proxy_depth_dir):
        shutil.rmtree(p)
    slow = dict(FAST_MAP)
    slow.update({"mapper.final_iterations": 400, "mapper.checkpoint_every_iters": 10})
    code = (
        "from tomgs_formats.workspace import Workspace\n"
        "from tomgs_recon.stages.pipeline import make_config, stage_module\n"
        f"cfg = make_config('map', **{slow!r})\n"
        f"stage_module('map').run(Workspace({str(ws.root)!r}), cfg)\n"
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not ws.map_checkpoint.exists() and time.time() - t0 < 240 and proc.poll() is None:
        time.sleep(0.2)
    assert ws.map_checkpoint.exists(), "mapping never wrote a checkpoint"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if proc.returncode != -9:
        pytest.skip("mapping finished before it could be killed")
    assert not ws.splats_ply.exists()                          # nothing that looks finished
    assert Manifest(ws).stage("map")["status"] == "running"
    from tomgs_recon.stages.pipeline import make_config, stage_module

    res = stage_module("map").run(ws, make_config("map", **slow))
    assert not res.skipped and res.figures["resumed"] is True
    assert ws.splats_ply.exists() and Manifest(ws).stage("map")["status"] == "done"


def test_render_video_and_canonical_option(done_ws, tmp_path):
    """`tomgs render --video` writes a flythrough of every frame (with the interpolated appearance);
    `--no-appearance` writes the map alone and no canonical folder."""
    import cv2

    from tomgs_formats.images import read_image
    from tomgs_recon.stages.render import RenderConfig, run as render_run
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(done_ws.root, ws.root)
    render_run(ws, RenderConfig(backend="cpu", video=True), force=True)
    cap = cv2.VideoCapture(str(ws.renders_dir / "flythrough.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    cap.release()
    assert ok and first.shape[:2] == (128, 160) and n == len(json.loads(ws.frames_json.read_text())["frames"])
    with_app = {p.name: read_image(p) for p in ws.renders_dir.glob("*.png")}
    canon = {p.name: read_image(p) for p in (ws.renders_dir / "canonical").glob("*.png")}
    render_run(ws, RenderConfig(backend="cpu", appearance=False), force=True)
    assert not (ws.renders_dir / "canonical").exists()
    plain = {p.name: read_image(p) for p in ws.renders_dir.glob("*.png")}
    assert plain.keys() == canon.keys() == with_app.keys()
    # a radiometric map: the 8-bit render is the enhancement of its counts; without the per-frame
    # terms (and the sensor field) the counts, and so the 8-bit render, change
    assert any(np.abs(plain[k].astype(int) - with_app[k]).max() > 0 for k in plain)


def test_run_passes_the_map_target_and_temperature_calibration(tmp_path, monkeypatch):
    """`tomgs run --target radiometric --two-point ...` reaches the map stage's config."""
    import tomgs_recon.stages.pipeline as pipeline
    from tomgs_recon.stages.pipeline import make_config

    seen = {}

    def fake_run(ws, cfg):
        seen["cfg"] = cfg
        return []

    monkeypatch.setattr(pipeline, "run_pipeline", fake_run)
    r = CliRunner().invoke(app, ["run", str(tmp_path / "in"), str(tmp_path / "ws"), "--target", "radiometric",
                                 "--two-point", "7000:293.15,7900:343.15", "--appearance", "global",
                                 "--submaps", "auto"])
    assert r.exit_code == 0, r.output
    ov = seen["cfg"].overrides["map"]
    mc = make_config("map", **ov)
    assert mc.target == "radiometric" and mc.mapper.appearance.model == "global"
    assert mc.two_point == (7000.0, 293.15, 7900.0, 343.15)
    assert mc.submaps.count == "auto"
    r = CliRunner().invoke(app, ["run", str(tmp_path / "in"), str(tmp_path / "ws"), "--two-point", "7000"])
    assert r.exit_code != 0 and "--two-point" in r.output
