"""Workspace contract: atomic artifacts, manifest skip/force logic, kill -9 safety, CLI shell."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.frames import FrameRecord, read_camera, read_frames, write_camera, write_frames
from tomgs_formats.manifest import Manifest, run_stage
from tomgs_formats.workspace import Workspace, atomic_dir, atomic_file, clean_stale_tmp
from tomgs_recon.geometry.camera import PinholeCamera


def test_atomic_file_and_dir_leave_nothing_on_failure(tmp_path):
    target = tmp_path / "a.txt"
    with pytest.raises(RuntimeError):
        with atomic_file(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    d = tmp_path / "out"
    with atomic_dir(d) as tmp:
        (tmp / "x").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_dir(d) as tmp:
            (tmp / "y").write_text("2")
            raise RuntimeError("boom")
    assert sorted(p.name for p in d.iterdir()) == ["x"]          # old complete content kept
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_run_stage_skips_reruns_and_forces(tmp_path):
    ws = Workspace(tmp_path)
    inp = tmp_path / "in.txt"
    inp.write_text("v1")
    out = tmp_path / "out.txt"
    calls = []

    def work():
        calls.append(1)
        out.write_text("done")
        return {"n": len(calls)}

    r1 = run_stage(ws, "s", {"p": 1}, [inp], [out], work)
    r2 = run_stage(ws, "s", {"p": 1}, [inp], [out], work)
    assert not r1.skipped and r2.skipped and len(calls) == 1
    run_stage(ws, "s", {"p": 2}, [inp], [out], work)              # parameter change reruns
    inp.write_text("v2-changed")
    run_stage(ws, "s", {"p": 2}, [inp], [out], work)              # input change reruns
    run_stage(ws, "s", {"p": 2}, [inp], [out], work, force=True)  # --force reruns
    assert len(calls) == 4
    out.unlink()
    run_stage(ws, "s", {"p": 2}, [inp], [out], work)              # missing output reruns
    assert len(calls) == 5
    rec = Manifest(ws).stage("s")
    assert rec["status"] == "done" and rec["figures"] == {"n": 5} and rec["version"]


def test_failed_stage_is_recorded_and_not_skipped(tmp_path):
    ws = Workspace(tmp_path)
    with pytest.raises(ValueError):
        run_stage(ws, "s", {}, [], [], lambda: (_ for _ in ()).throw(ValueError("bad value 7")))
    rec = Manifest(ws).stage("s")
    assert rec["status"] == "failed" and "bad value 7" in rec["error"]


def test_kill_9_mid_stage_leaves_no_finished_artifact(tmp_path):
    code = f"""
import os, signal
from pathlib import Path
from tomgs_formats.workspace import Workspace, atomic_dir
from tomgs_formats.manifest import run_stage
ws = Workspace(Path({str(tmp_path)!r}))
def work():
    with atomic_dir(ws.enhanced_dir) as tmp:
        (tmp / "000000.png").write_bytes(b"x")
        os.kill(os.getpid(), signal.SIGKILL)
    return {{}}
run_stage(ws, "enhance", {{}}, [], [ws.enhanced_dir], work)
"""
    p = subprocess.run([sys.executable, "-c", code])
    assert p.returncode == -9
    ws = Workspace(tmp_path)
    assert not ws.enhanced_dir.exists()
    assert Manifest(ws).stage("enhance")["status"] == "running"   # never marked done
    assert clean_stale_tmp(tmp_path) == 1


def test_frames_and_camera_round_trip(tmp_path):
    ws = Workspace(tmp_path)
    frames = [FrameRecord(i, f"{i:06d}.png", 0.1 * i, f"src{i}", ["frozen"] if i == 2 else []) for i in range(4)]
    write_frames(ws, frames)
    back = read_frames(ws)
    assert back == frames and back[2].frozen
    cam = PinholeCamera(300.0, 301.0, 159.5, 127.5, 320, 256)
    write_camera(ws, cam, {"distortion_model": "radtan"})
    assert read_camera(ws) == cam
    assert json.loads(ws.camera_json.read_text())["original"]["distortion_model"] == "radtan"
    bad = [FrameRecord(0, "a", 1.0), FrameRecord(1, "b", 1.0)]
    with pytest.raises(ValueError, match="duplicate timestamp"):
        write_frames(ws, bad)


def test_camera_resize_rule():
    cam = PinholeCamera(400.0, 400.0, 319.5, 255.5, 640, 512)
    half = cam.resized(320, 256)
    assert (half.fx, half.cx, half.cy) == (200.0, 159.5, 127.5)   # centre stays the centre


def test_cli_help_lists_every_stage_and_version():
    r = CliRunner().invoke(app, ["--help"])
    assert r.exit_code == 0
    for s in "ingest enhance depth track map render eval export mesh run simulate".split():
        assert s in r.output
    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and "tomgs 0.1.0" in r.output
