"""`tomgs depth --model external` and `--model none`, the prior-map readers (npy, 16-bit PNG, PFM,
EXR), frame matching by stem, resizing, and the priors read-back helpers."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.frames import FrameRecord, write_camera, write_frames
from tomgs_formats.images import write_png
from tomgs_formats.priors import (exr_support, list_prior_maps, read_pfm, read_prior_map, read_priors,
                                  write_pfm)
from tomgs_formats.workspace import Workspace
from tomgs_recon.depth.base import resize_map, to_depth, to_disparity
from tomgs_recon.depth.external import candidate_stems, match_maps
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera

W, H, N = 160, 128, 3
runner = CliRunner()


def make_ws(root: Path, n: int = N) -> Workspace:
    ws = Workspace(root)
    for i in range(n):
        write_png(ws.enhanced_frame(i), np.full((H, W), 100 + i, np.uint8))
    write_frames(ws, [FrameRecord(i, f"{i:06d}.png", 0.1 * i, f"/seq/thermal/frame_{i:04d}.tiff") for i in range(n)])
    write_camera(ws, PinholeCamera(150.0, 150.0, 79.5, 63.5, W, H))
    return ws


def disp_field(i: int, w: int = W, h: int = H) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return (0.2 + 0.5 * xx / w + 0.3 * yy / h + 0.05 * i).astype(np.float32)


def invoke(*args):
    return runner.invoke(app, ["depth", *map(str, args)])


def one_line(r) -> str:
    return " ".join(r.output.split())


# --- file readers ---------------------------------------------------------------------------
def test_pfm_roundtrip_and_byte_order(tmp_path):
    a = np.random.default_rng(1).random((7, 5)).astype(np.float32)
    write_pfm(tmp_path / "a.pfm", a)
    assert np.array_equal(read_pfm(tmp_path / "a.pfm"), a)
    c = np.random.default_rng(2).random((4, 6, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", c)
    assert np.array_equal(read_pfm(tmp_path / "c.pfm"), c)
    assert np.array_equal(read_prior_map(tmp_path / "c.pfm"), c[:, :, 0])
    # big-endian file (positive scale), bottom row first, written by hand
    (tmp_path / "b.pfm").write_bytes(b"Pf\n5 7\n1.0\n" + a[::-1].astype(">f4").tobytes())
    assert np.array_equal(read_pfm(tmp_path / "b.pfm"), a)
    (tmp_path / "t.pfm").write_bytes(b"Pf\n5 7\n-1.0\n" + b"\0" * 10)
    with pytest.raises(InputError, match="truncated PFM"):
        read_pfm(tmp_path / "t.pfm")


def test_png16_needs_scale_and_rejects_colour(tmp_path):
    raw = (disp_field(0) * 1000).astype(np.uint16)
    write_png(tmp_path / "m.png", raw)
    assert np.allclose(read_prior_map(tmp_path / "m.png", scale=1000.0), raw / 1000.0)
    with pytest.raises(InputError, match="--scale"):
        read_prior_map(tmp_path / "m.png")
    write_png(tmp_path / "col.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="single-channel"):
        read_prior_map(tmp_path / "col.png", scale=1.0)


def test_exr_supported_or_clear_error(tmp_path):
    ok, reason = exr_support()
    p = tmp_path / "m.exr"
    if not ok:
        p.write_bytes(b"v/1\x01")        # OpenEXR magic; never decoded
        with pytest.raises(InputError, match="convert the maps to .npy or .pfm"):
            read_prior_map(p)
        pytest.skip(f"EXR import not testable here: {reason}")
    a = disp_field(0)
    assert cv2.imwrite(str(p), a)
    assert np.allclose(read_prior_map(p), a)


def test_map_listing_prefers_float_formats(tmp_path):
    np.save(tmp_path / "000000.npy", disp_field(0))
    write_png(tmp_path / "000000.png", np.zeros((H, W, 3), np.uint8))        # a colour preview
    write_png(tmp_path / "000001.png", np.zeros((H, W), np.uint16))
    (tmp_path / "meta.json").write_text("{}")
    found = list_prior_maps(tmp_path)
    assert found["000000"].suffix == ".npy" and found["000001"].suffix == ".png" and "meta" not in found
    assert set(list_prior_maps(tmp_path, "png16")) == {"000000", "000001"}


def test_matching_by_stem():
    assert candidate_stems("000003", "000003.png", "/x/frame_0003.tiff") == ["000003", "frame_0003"]
    avail = {"frame_0000": "a", "000001": "b"}
    assert match_maps([("000000", "000000.png", "/x/frame_0000.tiff"), ("000001", "", "")], avail) == ["a", "b"]
    with pytest.raises(InputError, match="no prior map for frame 000002"):
        match_maps([("000001", "", ""), ("000002", "000002.png", "/x/frame_0002.tiff")], avail, "D")


def test_resize_map_keeps_invalid_pixels_out():
    a = np.full((64, 80), 2.0, np.float32)
    a[:, :40] = 0.0                                              # left half invalid
    big = resize_map(a, 160, 128)
    small = resize_map(a, 40, 32)
    for r in (big, small):
        v = r[r > 0]
        assert np.allclose(v, 2.0, atol=1e-5)                    # no value mixed with the zeros
        assert 0.45 < (r > 0).mean() < 0.55
    d = np.array([[0.0, 2.0, 4.0]], np.float32)
    assert np.allclose(to_disparity(d, "depth"), [[0.0, 0.5, 0.25]])
    assert np.allclose(to_depth(to_disparity(d, "depth"), "disparity"), d)


# --- the stage through the CLI ----------------------------------------------------------------
def test_external_npy_same_size(tmp_path):
    ws = make_ws(tmp_path / "ws")
    src = tmp_path / "maps"
    src.mkdir()
    for i in range(N):
        np.save(src / f"{i:06d}.npy", disp_field(i))
    r = invoke(ws.root, "--model", "external", "--from", src, "--prior-kind", "disparity")
    assert r.exit_code == 0, r.output
    maps, meta = read_priors(ws)
    assert meta["kind"] == "disparity" and meta["metric"] is False and meta["model"] == "external"
    for i in range(N):
        assert np.array_equal(maps[i], disp_field(i))
        assert ws.prior_frame(i).with_suffix(".png").exists()


def test_external_png16_from_simulator_meta_resized(tmp_path):
    """The simulator's meta.json supplies kind/scale; maps named by the source stem, at 2x size."""
    ws = make_ws(tmp_path / "ws")
    src = tmp_path / "prior"
    src.mkdir()
    for i in range(N):
        write_png(src / f"frame_{i:04d}.png", np.round(disp_field(i, 2 * W, 2 * H) * 1000).astype(np.uint16))
    (src / "meta.json").write_text(json.dumps({"kind": "disparity", "metric": False, "format": "png16", "scale": 1000}))
    r = invoke(ws.root, "--model", "external", "--from", src)
    assert r.exit_code == 0, r.output
    maps, meta = read_priors(ws)
    assert maps.shape == (N, H, W) and meta["kind"] == "disparity" and meta["scale"] == 1000.0
    assert meta["resized_from"] == [[2 * H, 2 * W]]
    assert np.abs(maps - np.stack([disp_field(i) for i in range(N)])).max() < 2e-3
    # conflicting declaration is refused
    r = invoke(ws.root, "--model", "external", "--from", src, "--prior-kind", "depth", "--force")
    assert r.exit_code == 1 and "contradicts" in r.output


def test_external_pfm_upsampled_depth(tmp_path):
    ws = make_ws(tmp_path / "ws")
    src = tmp_path / "pfm"
    src.mkdir()
    for i in range(N):
        d = 1.0 / disp_field(i, W // 2, H // 2)
        d[0, 0] = np.nan                                         # invalid input pixel
        write_pfm(src / f"{i:06d}.pfm", d)
    r = invoke(ws.root, "--model", "external", "--from", src, "--prior-kind", "depth", "--metric")
    assert r.exit_code == 0, r.output
    maps, meta = read_priors(ws)
    assert meta["kind"] == "depth" and meta["metric"] is True and np.isfinite(maps).all()
    assert maps[0, 0, 0] == 0.0                                  # NaN -> invalid, not smeared
    ref = 1.0 / disp_field(1)
    assert np.abs(maps[1][4:-4, 4:-4] - ref[4:-4, 4:-4]).max() < 0.05 * ref.max()


def test_external_missing_frame_and_undeclared_kind(tmp_path):
    ws = make_ws(tmp_path / "ws")
    src = tmp_path / "maps"
    src.mkdir()
    for i in (0, 1):
        np.save(src / f"{i:06d}.npy", disp_field(i))
    r = invoke(ws.root, "--model", "external", "--from", src, "--prior-kind", "disparity")
    assert r.exit_code == 1 and "no prior map for frame 000002" in one_line(r)
    assert not ws.priors_dir.exists()                            # nothing half-written
    np.save(src / "000002.npy", disp_field(2))
    r = invoke(ws.root, "--model", "external", "--from", src)
    assert r.exit_code == 1 and "--prior-kind" in one_line(r)
    r = invoke(ws.root, "--model", "external", "--from", tmp_path / "nope", "--prior-kind", "depth")
    assert r.exit_code == 1 and "does not exist" in one_line(r)


def test_none_leaves_no_priors(tmp_path):
    ws = make_ws(tmp_path / "ws")
    src = tmp_path / "maps"
    src.mkdir()
    for i in range(N):
        np.save(src / f"{i:06d}.npy", disp_field(i))
    assert invoke(ws.root, "--model", "external", "--from", src, "--prior-kind", "disparity").exit_code == 0
    assert ws.priors_meta_json.exists()
    r = invoke(ws.root, "--model", "none")
    assert r.exit_code == 0, r.output
    assert not ws.priors_dir.exists() and read_priors(ws) is None
    man = json.loads(ws.manifest_json.read_text())["stages"]["depth"]
    assert man["status"] == "done" and man["params"]["model"] == "none"
