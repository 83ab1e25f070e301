"""Data safety: tomgs never destroys what it did not write, never runs code from a data file, lets
one writer at a time into a workspace, rejects non-finite values, and answers bad input with one
`error:` line (never a traceback)."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats import trajectory as tj
from tomgs_formats.calibration import write_calibration, Calibration
from tomgs_formats.checkpoint import load_checkpoint, save_checkpoint
from tomgs_formats.images import write_png
from tomgs_formats.manifest import Manifest
from tomgs_formats.workspace import Workspace

W, H, N = 64, 48, 6
runner = CliRunner()


def cli(*args):
    return runner.invoke(app, [*map(str, args)])


def one_error_line(r) -> str:
    """The single `error:` line of a failed command (asserting exit 1 and no traceback)."""
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit), r.output
    errs = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1, r.output
    return errs[0]


def make_input(root: Path, n: int = N) -> Path:
    """A tiny raw 16-bit sequence folder (textured, moving) with calibration and times."""
    (root / "thermal").mkdir(parents=True)
    yy, xx = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(1)
    for i in range(n):
        img = 3000 + 400 * np.sin((xx + 2 * i) / 5.0) * np.cos(yy / 7.0) + rng.normal(0, 20, (H, W))
        write_png(root / "thermal" / f"{i:06d}.png", img.astype(np.uint16))
    (root / "times.txt").write_text("".join(f"{10 + 0.1 * i:.3f}\n" for i in range(n)))
    write_calibration(root / "calib.yaml", Calibration(60.0, 60.0, 31.5, 23.5, W, H))
    return root


def tree_state(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (tomgs's lock and fingerprint cache excepted) with its bytes."""
    skip = {".tomgs.lock", ".tomgs.lock.json", ".tomgs-fingerprints.json"}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in skip}


@pytest.fixture(scope="module")
def enhanced_ws(tmp_path_factory) -> Workspace:
    """An ingested + enhanced workspace with a trajectory standing in for the tracker's output."""
    base = tmp_path_factory.mktemp("safety")
    src = make_input(base / "in")
    ws = Workspace(base / "ws")
    assert cli("ingest", src, ws.root, "--resize", "native").exit_code == 0
    assert cli("enhance", ws.root).exit_code == 0
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, 0, 3] = 0.05 * np.arange(N)
    tj.write_tum(ws.trajectory_txt, 10 + 0.1 * np.arange(N), T)
    return ws


@pytest.fixture
def ws_copy(enhanced_ws, tmp_path) -> Workspace:
    dst = tmp_path / "wscopy"
    shutil.copytree(enhanced_ws.root, dst)
    return Workspace(dst)


# ------------------------------------------------------------------------------------------
# 1. exports never delete what tomgs did not write
# ------------------------------------------------------------------------------------------
def test_export_refuses_a_foreign_folder_and_keeps_its_files(ws_copy, tmp_path):
    p = tmp_path / "p"
    p.mkdir()
    (p / "thesis.tex").write_text("x")
    line = one_error_line(cli("export", ws_copy.root, "colmap", p))
    assert "not empty" in line and str(p) in line
    assert (p / "thesis.tex").read_text() == "x"
    # --overwrite replaces it; a second export into its own folder needs no flag
    assert cli("export", ws_copy.root, "colmap", p, "--overwrite").exit_code == 0
    assert not (p / "thesis.tex").exists() and (p / "sparse" / "0").is_dir() and (p / ".tomgs-export.json").is_file()
    assert cli("export", ws_copy.root, "colmap", p).exit_code == 0


@pytest.mark.parametrize("target", ["ws", "parent", "inside"])
def test_export_never_touches_a_workspace(ws_copy, target):
    out = {"ws": ws_copy.root, "parent": ws_copy.root.parent, "inside": ws_copy.root / "raw"}[target]
    before = tree_state(ws_copy.root)
    for extra in ([], ["--overwrite"]):
        line = one_error_line(cli("export", ws_copy.root, "colmap", out, *extra))
        assert "workspace" in line or (not extra and "not empty" in line)
    assert tree_state(ws_copy.root) == before


def test_export_files_are_not_overwritten_without_consent(ws_copy, tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    assert "file exists" in one_error_line(cli("export", ws_copy.root, "traj", f))
    assert f.read_text() == "mine"
    t = tmp_path / "traj.txt"
    assert cli("export", ws_copy.root, "traj", t).exit_code == 0
    assert cli("export", ws_copy.root, "traj", t).exit_code == 0          # tomgs's own file: replaced
    assert cli("export", ws_copy.root, "traj", f, "--overwrite").exit_code == 0
    inside = ws_copy.root / "frames.json"
    before = inside.read_bytes()
    one_error_line(cli("export", ws_copy.root, "traj", inside, "--overwrite"))
    assert inside.read_bytes() == before


def test_simulate_and_render_out_refuse_a_workspace(ws_copy):
    before = tree_state(ws_copy.root)
    assert "workspace" in one_error_line(cli("simulate", ws_copy.root, "--frames", "4", "--size", "64x48"))
    assert tree_state(ws_copy.root) == before


def test_ingest_refuses_a_foreign_non_empty_folder(tmp_path):
    src = make_input(tmp_path / "in")
    home = tmp_path / "home"
    home.mkdir()
    (home / "raw").mkdir()
    (home / "raw" / "holiday.png").write_bytes(b"photo")
    assert "not a tomgs workspace" in one_error_line(cli("ingest", src, home))
    assert (home / "raw" / "holiday.png").read_bytes() == b"photo"
    assert "not a tomgs workspace" in one_error_line(cli("run", src, home))


# ------------------------------------------------------------------------------------------
# 2. no code runs from a data file
# ------------------------------------------------------------------------------------------
class _Boom:
    """Unpickling this creates the file ``path`` (proof that code ran)."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def _plant_pickle(path: Path, marker: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_state_dict": _Boom(str(marker))}, path)


def test_map_checkpoint_round_trip_and_pickle_refused(tmp_path):
    state = {"model": {"means": torch.randn(5, 3)}, "opt": {"state": {0: {"step": torch.tensor(3.0)}},
                                                           "param_groups": [{"lr": 1e-3, "betas": (0.9, 0.99)}]},
             "rng": {"state": {"state": 2 ** 100 + 7, "inc": 5}}, "vis": {3: torch.ones(2, dtype=torch.bool)},
             "log": {"loss": [0.5, float("nan")]}, "phase": "final", "app": np.zeros((2, 2), np.float32), "n": None}
    p = tmp_path / "checkpoint.npz"
    save_checkpoint(p, state)
    back = load_checkpoint(p)
    assert torch.equal(back["model"]["means"], state["model"]["means"])
    assert back["opt"]["state"][0]["step"].item() == 3.0 and back["opt"]["param_groups"][0]["betas"] == (0.9, 0.99)
    assert back["rng"]["state"]["state"] == 2 ** 100 + 7 and back["vis"][3].dtype == torch.bool
    assert np.isnan(back["log"]["loss"][1]) and back["phase"] == "final" and back["n"] is None
    marker = tmp_path / "ran"
    bad = tmp_path / "bad.npz"
    bad.write_bytes(pickle.dumps(_Boom(str(marker))))
    with pytest.raises(Exception) as e:
        load_checkpoint(bad)
    assert "checkpoint" in str(e.value) and not marker.exists()
    obj = tmp_path / "obj.npz"
    np.savez(obj, __tree__=np.array([_Boom(str(marker))], dtype=object))
    with pytest.raises(Exception):
        load_checkpoint(obj)
    assert not marker.exists()


def test_no_loader_runs_a_planted_pickle(tmp_path, monkeypatch):
    from test_depth_models import HUBCONF, make_ws

    marker = tmp_path / "code_ran"
    ws = make_ws(tmp_path / "ws")
    # Metric3D checkpoint (no fallback to a full unpickle)
    repo = tmp_path / "Metric3D"
    repo.mkdir()
    (repo / "hubconf.py").write_text(HUBCONF)
    ckpt = tmp_path / "metric.pth"
    _plant_pickle(ckpt, marker)
    line = one_error_line(cli("depth", ws.root, "--model", "metric3d", "--weights", ckpt, "--code", repo))
    assert "weights_only" in line and not marker.exists()
    # DROID weights
    from tomgs_recon.errors import InputError
    from tomgs_recon.tracking.droid_operator import load_droid_weights
    droid = tmp_path / "droid.pth"
    _plant_pickle(droid, marker)
    with pytest.raises(InputError):
        load_droid_weights(droid)
    # LPIPS weights
    from tomgs_formats.weights import LPIPS_BACKBONE_FILE as BACKBONE_FILE, LPIPS_LINEAR_FILE as LINEAR_FILE
    from tomgs_recon.stages.eval import load_lpips
    lp = tmp_path / "lpips"
    _plant_pickle(lp / BACKBONE_FILE, marker)
    _plant_pickle(lp / LINEAR_FILE, marker)
    monkeypatch.setenv("TOMGS_LPIPS_DIR", str(lp))
    model, why = load_lpips()
    assert model is None and "unusable" in why
    # external priors and depth maps stored as pickled object arrays
    pri = tmp_path / "priors"
    pri.mkdir()
    for i in range(N - 2):
        np.save(pri / f"frame_{i:04d}.npy", np.array([_Boom(str(marker))], dtype=object), allow_pickle=True)
    one_error_line(cli("depth", ws.root, "--model", "external", "--from", pri))
    from tomgs_formats.depthmaps import read_depth
    with pytest.raises(InputError):
        read_depth(pri / "frame_0000.npy")
    # appearance grids as a pickled object array
    from tomgs_formats.appearance import read_appearance
    app = tmp_path / "appearance.npz"
    np.savez(app, grids=np.array([_Boom(str(marker))], dtype=object), frames=np.zeros(1, np.int64))
    with pytest.raises(InputError):
        read_appearance(app)
    assert not marker.exists()


def test_hf_loader_refuses_a_pickled_bin(tmp_path, da_dir):
    from test_depth_models import make_ws

    marker = tmp_path / "code_ran"
    d = tmp_path / "da"
    shutil.copytree(da_dir, d)
    for f in d.glob("*.safetensors"):
        f.unlink()
    _plant_pickle(d / "pytorch_model.bin", marker)
    ws = make_ws(tmp_path / "ws")
    line = one_error_line(cli("depth", ws.root, "--model", "depth-anything-v2", "--weights", d))
    assert "cannot load" in line and not marker.exists()


from test_depth_models import da_dir  # noqa: E402,F401  (fixture)


# ------------------------------------------------------------------------------------------
# 3. one writer at a time
# ------------------------------------------------------------------------------------------
def _hold_lock(root: Path, stage: str) -> subprocess.Popen:
    code = ("import sys\nfrom tomgs_formats.lock import workspace_lock\n"
            f"with workspace_lock({str(root)!r}, {stage!r}):\n    print('held', flush=True)\n    sys.stdin.read()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_writer_is_refused_and_live_temp_files_survive(ws_copy):
    live_tmp = ws_copy.root / ".enhanced.dir-0123abcd.tmp"
    live_tmp.mkdir()
    (live_tmp / "000000.png").write_bytes(b"being written")
    holder = _hold_lock(ws_copy.root, "enhance")
    try:
        before = tree_state(ws_copy.root)
        line = one_error_line(cli("enhance", ws_copy.root, "--force", "--method", "clahe"))
        assert "workspace busy: enhance since" in line and f"(pid {holder.pid})" in line
        src = ws_copy.root.parent / "in2"
        make_input(src)
        assert "workspace busy" in one_error_line(cli("ingest", src, ws_copy.root, "--force"))
        assert tree_state(ws_copy.root) == before and live_tmp.is_dir()
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    # the holder is gone: its leftovers are stale and the next writer removes them
    assert cli("enhance", ws_copy.root, "--method", "clahe").exit_code == 0
    assert not live_tmp.exists()


def test_concurrent_enhances_leave_a_consistent_workspace(ws_copy, tmp_path):
    cmd = [sys.executable, "-m", "tomgs_cli.app", "enhance", str(ws_copy.root), "--force", "--method"]
    procs = [subprocess.Popen(cmd + [m], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for m in ("fieldscale", "clahe")]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    codes = [p.returncode for p in procs]
    assert 0 in codes, outs
    for c, o in zip(codes, outs):
        assert c == 0 or (c == 1 and "workspace busy" in o), o
    method = Manifest(ws_copy).stage("enhance")["params"]["method"]
    ref = Workspace(tmp_path / "ref")
    shutil.copytree(ws_copy.root, ref.root)
    assert cli("enhance", ref.root, "--force", "--method", method).exit_code == 0
    for i in range(N):
        assert ws_copy.enhanced_frame(i).read_bytes() == ref.enhanced_frame(i).read_bytes()
    r = cli("enhance", ws_copy.root, "--method", method)
    assert r.exit_code == 0 and "up to date" in r.output


# ------------------------------------------------------------------------------------------
# 4-5. non-finite values and malformed files: one line naming the value, no traceback
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value,expect", [("cx", ".nan", "cx"), ("fx", ".inf", "fx"), ("k1", ".nan", "k1"),
                                              ("k1", "60.0", "degenerate undistortion")])
def test_non_finite_calibration_rejected(tmp_path, key, value, expect):
    src = make_input(tmp_path / "in")
    text = (src / "calib.yaml").read_text()
    if key == "k1":
        text = text.replace("distortion_model: none", "distortion_model: radtan") + f"k1: {value}\n"
    else:
        text = "\n".join(f"{key}: {value}" if ln.startswith(f"{key}:") else ln for ln in text.splitlines()) + "\n"
    (src / "calib.yaml").write_text(text)
    line = one_error_line(cli("ingest", src, tmp_path / "ws"))
    assert expect in line and "calib.yaml" in line


def test_bad_ground_truth_named(ws_copy, tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text("10.0 0 0 0 0 0 0 1\n10.1 nan 0 0 0 0 0 1\n")
    assert "gt.txt:2" in one_error_line(cli("eval", ws_copy.root, "--gt", gt))
    gt.write_text("10.0 0 0 0 0 0 0 1\n10.1 0 0 0 0 0 0 0\n")
    line = one_error_line(cli("eval", ws_copy.root, "--gt", gt))
    assert "gt.txt:2" in line and "zero length" in line


def _png_header(w: int, h: int) -> bytes:
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def test_huge_png_header_and_deep_yaml_are_one_line(tmp_path):
    src = make_input(tmp_path / "in")
    (src / "thermal" / "000003.png").write_bytes(_png_header(100000, 100000))
    assert "000003.png" in one_error_line(cli("ingest", src, tmp_path / "ws"))
    src2 = make_input(tmp_path / "in2")
    (src2 / "calib.yaml").write_text("a: " + "[" * 20000 + "]" * 20000 + "\n")
    assert "calib.yaml" in one_error_line(cli("ingest", src2, tmp_path / "ws2"))


def test_unexpected_failure_is_one_line_and_debug_shows_traceback(ws_copy, monkeypatch):
    import tomgs_recon.stages.export as export

    def broken(ws, cfg):
        raise ZeroDivisionError("boom")
    monkeypatch.setattr(export, "export_traj", broken)   # run() looks it up in the module at call time
    line = one_error_line(cli("export", ws_copy.root, "traj", ws_copy.root.parent / "t.txt"))
    assert "ZeroDivisionError: boom" in line and "--debug" in line
    r = cli("--debug", "export", ws_copy.root, "traj", ws_copy.root.parent / "t.txt")
    assert r.exit_code != 0 and isinstance(r.exception, ZeroDivisionError)


# ------------------------------------------------------------------------------------------
# 6. no silent acceptance
# ------------------------------------------------------------------------------------------
def test_priors_of_another_aspect_refused_unless_asked(ws_copy, tmp_path):
    pri = tmp_path / "pri"
    pri.mkdir()
    for i in range(N):
        np.save(pri / f"{i:06d}.npy", np.full((30, 30), 2.0, np.float32))
    line = one_error_line(cli("depth", ws_copy.root, "--model", "external", "--from", pri, "--prior-kind", "depth"))
    assert "30x30" in line and "aspect ratio" in line and "--resize-priors" in line
    r = cli("depth", ws_copy.root, "--model", "external", "--from", pri, "--prior-kind", "depth", "--resize-priors")
    assert r.exit_code == 0 and "resized to the working" in r.output, r.output
    for i in range(N):  # same aspect, another size: resized, with a warning
        np.save(pri / f"{i:06d}.npy", np.full((2 * H, 2 * W), 2.0, np.float32))
    r = cli("depth", ws_copy.root, "--model", "external", "--from", pri, "--prior-kind", "depth")
    assert r.exit_code == 0 and "resized to the working" in r.output, r.output


def test_priors_at_the_input_size_are_resized_like_the_frames(tmp_path):
    src = make_input(tmp_path / "in")
    ws = tmp_path / "ws"
    assert cli("ingest", src, ws, "--resize", f"{W // 2}x{H // 2}").exit_code == 0
    pri = tmp_path / "pri"
    pri.mkdir()
    for i in range(N):
        np.save(pri / f"{i:06d}.npy", np.full((H, W), 2.0, np.float32))
    r = cli("depth", ws, "--model", "external", "--from", pri, "--prior-kind", "depth")
    assert r.exit_code == 0 and f"resized to the working {W // 2}x{H // 2}" in r.output, r.output


def test_all_invalid_priors_switch_dso_off(ws_copy, tmp_path, caplog):
    pri = tmp_path / "pri"
    pri.mkdir()
    for i in range(N):
        np.save(pri / f"{i:06d}.npy", np.zeros((H, W), np.float32))
    assert cli("depth", ws_copy.root, "--model", "external", "--from", pri, "--prior-kind", "depth").exit_code == 0
    from tomgs_recon.stages.track import _load_prior

    with caplog.at_level("WARNING", logger="tomgs"):
        assert _load_prior(ws_copy, N, (H, W)) is None
    assert "DSO layer off" in caplog.text


def test_duplicate_frame_names_rejected(ws_copy, tmp_path):
    d = json.loads(ws_copy.frames_json.read_text())
    d["frames"][3]["name"] = d["frames"][2]["name"]
    ws_copy.frames_json.write_text(json.dumps(d))
    assert "more than once" in one_error_line(cli("export", ws_copy.root, "colmap", tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_interrupted_upstream_stage_is_warned_about(ws_copy, tmp_path):
    man = Manifest(ws_copy)
    data = man.load()
    data["stages"]["ingest"]["status"] = "running"      # as a killed `tomgs ingest` leaves it
    man.save(data)
    pri = tmp_path / "pri"
    pri.mkdir()
    for i in range(N):
        np.save(pri / f"{i:06d}.npy", np.full((H, W), 2.0, np.float32))
    r = cli("depth", ws_copy.root, "--model", "external", "--from", pri, "--prior-kind", "depth")
    assert r.exit_code == 0, r.output
    assert "warning:" in r.output and "ingest stage that writes it was interrupted" in r.output


def test_bad_input_leaves_the_manifest_untouched(ws_copy, tmp_path):
    before = tree_state(ws_copy.root)
    src = make_input(tmp_path / "in")
    (src / "times.txt").write_text("".join(f"{10 + 0.1 * i:.3f}\n" for i in range(N - 1)) + "inf\n")
    one_error_line(cli("ingest", src, ws_copy.root, "--force"))
    assert tree_state(ws_copy.root) == before


# ------------------------------------------------------------------------------------------
# 7. content fingerprints: identical data does not rerun later stages
# ------------------------------------------------------------------------------------------
def test_reingesting_identical_data_skips_later_stages(tmp_path):
    src = make_input(tmp_path / "in")
    ws = tmp_path / "ws"
    assert cli("ingest", src, ws).exit_code == 0
    assert cli("enhance", ws).exit_code == 0
    for p in (src / "thermal").iterdir():          # same bytes, new modification times
        os.utime(p, (p.stat().st_atime + 100, p.stat().st_mtime + 100))
    r = cli("ingest", src, ws)
    assert r.exit_code == 0 and "up to date" in r.output
    assert cli("ingest", src, ws, "--force").exit_code == 0   # rewrites raw/ with identical frames
    r = cli("enhance", ws)
    assert r.exit_code == 0 and "up to date" in r.output


def test_render_after_a_killed_map_warns(ws_copy):
    """A killed `tomgs map` leaves an earlier run's splats.ply and a manifest saying "running"."""
    from tomgs_formats.splat_ply import write_splat_ply

    rng = np.random.default_rng(0)
    n = 200
    write_splat_ply(ws_copy.splats_ply, rng.normal(0, 0.3, (n, 3)) + [0, 0, 2], np.tile([1.0, 0, 0, 0], (n, 1)),
                    np.full((n, 3), -3.0), np.full(n, 2.0), rng.uniform(0, 1, n))
    ws_copy.keyframes_json.write_text(json.dumps({"keyframes": [{"index": 1}, {"index": 3}]}))
    man = Manifest(ws_copy)
    data = man.load()
    data["stages"]["map"] = {"status": "running", "started": "2026-01-01T00:00:00+00:00",
                             "outputs": ["map/splats.ply", "proxy_depth", "map/train_log.json", "map/frames.json"]}
    man.save(data)
    r = cli("render", ws_copy.root, "--force", "--backend", "cpu")
    assert r.exit_code == 0, r.output
    assert "map/splats.ply: the map stage that writes it was interrupted" in r.output
