"""`tomgs depth` with network backends: tiny random Depth Anything / ZoeDepth built here with
transformers, saved with save_pretrained, run through the real CLI strictly offline; Metric3D
through torch.hub source="local" on a stand-in repository; missing-weights errors."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.frames import FrameRecord, write_camera, write_frames
from tomgs_formats.images import write_png
from tomgs_formats.priors import files_sha1, read_priors
from tomgs_formats.workspace import Workspace
from tomgs_recon.geometry.camera import PinholeCamera

W, H, N = 160, 128, 4
runner = CliRunner()


def make_ws(root: Path, n: int = N) -> Workspace:
    ws = Workspace(root)
    yy, xx = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(0)
    for i in range(n):
        img = 60 + 120 * (xx + 3 * i) / W + 40 * np.sin(yy / 9.0) + rng.normal(0, 4, (H, W))
        write_png(ws.enhanced_frame(i), np.clip(img, 0, 255).astype(np.uint8))
    write_frames(ws, [FrameRecord(i, f"frame_{i:04d}.png", 0.1 * i, f"/data/thermal/frame_{i:04d}.tiff")
                      for i in range(n)])
    write_camera(ws, PinholeCamera(150.0, 150.0, 79.5, 63.5, W, H))
    return ws


@pytest.fixture(scope="module")
def da_dir(tmp_path_factory) -> Path:
    pytest.importorskip("transformers", reason="optional extra [depth] not installed")
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(0)
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                      patch_size=14, image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[16, 16, 16, 16],
                              fusion_hidden_size=16, head_hidden_size=8)
    d = tmp_path_factory.mktemp("da")
    DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(d)
    # the released DA-V2 processor settings, at a tiny size
    DPTImageProcessor(do_resize=True, size={"height": 56, "width": 56}, keep_aspect_ratio=True,
                      ensure_multiple_of=14, resample=3, do_pad=False, image_mean=[0.485, 0.456, 0.406],
                      image_std=[0.229, 0.224, 0.225]).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def zoe_dir(tmp_path_factory) -> Path:
    pytest.importorskip("transformers", reason="optional extra [depth] not installed")
    from transformers import BeitConfig, ZoeDepthConfig, ZoeDepthForDepthEstimation, ZoeDepthImageProcessor

    torch.manual_seed(0)
    bb = BeitConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, patch_size=16,
                    image_size=64, out_features=["stage1", "stage2", "stage3", "stage4"],
                    reshape_hidden_states=False, use_relative_position_bias=True)
    cfg = ZoeDepthConfig(backbone_config=bb, neck_hidden_sizes=[16, 16, 16, 16], fusion_hidden_size=16,
                         bottleneck_features=16, num_relative_features=8, bin_embedding_dim=16,
                         num_attractors=[4, 2, 2, 1], initializer_range=0.2,
                         bin_configurations=[{"n_bins": 8, "min_depth": 1e-3, "max_depth": 10.0, "name": "nyu"}],
                         num_patch_transformer_layers=1, patch_transformer_hidden_size=16,
                         patch_transformer_intermediate_size=32, patch_transformer_num_attention_heads=2)
    d = tmp_path_factory.mktemp("zoe")
    ZoeDepthForDepthEstimation(cfg).eval().save_pretrained(d)
    ZoeDepthImageProcessor(do_resize=True, size={"height": 64, "width": 64}, keep_aspect_ratio=True,
                           ensure_multiple_of=32, do_pad=True).save_pretrained(d)
    return d


@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test (the hub must never be contacted)."""
    def refuse(*a, **k):
        raise AssertionError(f"network access attempted: {a[:2]}")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def invoke(*args: str):
    return runner.invoke(app, ["depth", *map(str, args)])


def check_priors(ws: Workspace, kind: str, metric: bool) -> np.ndarray:
    got = read_priors(ws)
    assert got is not None
    maps, meta = got
    assert maps.shape == (N, H, W) and maps.dtype == np.float32
    assert np.isfinite(maps).all() and (maps >= 0).all()
    assert meta["kind"] == kind and meta["metric"] is metric and meta["frames"] == N
    for i in range(N):
        assert ws.prior_frame(i).exists() and ws.prior_frame(i).with_suffix(".png").exists()
    return maps


def test_depth_anything_cli_offline(tmp_path, da_dir, no_network):
    from transformers import AutoImageProcessor, AutoModelForDepthEstimation

    ws = make_ws(tmp_path / "ws")
    r = invoke(ws.root, "--model", "depth-anything-v2", "--weights", da_dir, "--batch", "3")
    assert r.exit_code == 0, r.output
    assert "frames_per_s" in r.output
    maps = check_priors(ws, "disparity", False)
    meta = json.loads(ws.priors_meta_json.read_text())
    assert meta["model"] == "depth-anything-v2-small" and meta["model_type"] == "depth_anything"
    assert meta["weights_sha1"] == files_sha1([da_dir / "config.json", da_dir / "preprocessor_config.json",
                                               da_dir / "model.safetensors"])
    assert meta["input_size"] == [56, 70]                      # 518-style lower-bound resize, multiple of 14
    assert maps.std(axis=(1, 2)).min() > 0                     # a real (non-constant) prediction
    # same numbers as transformers' own pipeline (processor -> model -> post-processing)
    proc = AutoImageProcessor.from_pretrained(da_dir, local_files_only=True)
    model = AutoModelForDepthEstimation.from_pretrained(da_dir, local_files_only=True).eval()
    from tomgs_formats.images import read_image
    img = read_image(ws.enhanced_frame(2))
    with torch.no_grad():
        out = model(**proc(images=[np.repeat(img[..., None], 3, -1)], return_tensors="pt"))
    ref = proc.post_process_depth_estimation(out, target_sizes=[(H, W)])[0]["predicted_depth"].numpy()
    assert np.corrcoef(ref.ravel(), maps[2].ravel())[0, 1] > 0.98
    assert abs(ref.mean() - maps[2].mean()) < 0.05 * abs(ref).mean() + 1e-6
    man = json.loads(ws.manifest_json.read_text())["stages"]["depth"]
    assert man["status"] == "done" and man["figures"]["frames_per_s"] > 0
    r2 = invoke(ws.root, "--model", "depth-anything-v2", "--weights", da_dir, "--batch", "3")
    assert r2.exit_code == 0 and "skipped" in r2.output


def test_zoedepth_cli_metric_depth(tmp_path, zoe_dir, no_network):
    ws = make_ws(tmp_path / "ws")
    r = invoke(ws.root, "--model", "zoedepth", "--weights", zoe_dir, "--batch", "2")
    assert r.exit_code == 0, r.output
    maps = check_priors(ws, "depth", True)
    assert (maps > 0).all()
    meta = json.loads(ws.priors_meta_json.read_text())
    assert meta["model"] == "zoedepth-nyu-kitti" and meta["model_type"] == "zoedepth"


def test_zoe_padding_removed_exactly():
    """The frame box inside ZoeDepth's reflect-padded canvas maps back pixel-exactly."""
    from tomgs_recon.depth.hf import sample_to_frame, zoe_padding

    ph, pw = zoe_padding(H, W)
    assert (ph, pw) == (int(np.sqrt(H / 2) * 3), int(np.sqrt(W / 2) * 3))
    canvas = torch.zeros(1, H + 2 * ph, W + 2 * pw)
    ramp = torch.arange(W, dtype=torch.float32).expand(H, W) + 1
    canvas[0, ph:ph + H, pw:pw + W] = ramp
    box = (ph / (H + 2 * ph), (ph + H) / (H + 2 * ph), pw / (W + 2 * pw), (pw + W) / (W + 2 * pw))
    out = sample_to_frame(canvas, box, H, W)[0]
    assert torch.allclose(out, ramp, atol=1e-4)


def test_hf_cache_lookup_without_weights_flag(tmp_path, da_dir, monkeypatch, no_network):
    snap = tmp_path / "hub" / "models--depth-anything--Depth-Anything-V2-Small-hf"
    shutil.copytree(da_dir, snap / "snapshots" / "0123abcd")
    (snap / "refs").mkdir()
    (snap / "refs" / "main").write_text("0123abcd")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    ws = make_ws(tmp_path / "ws")
    r = invoke(ws.root, "--model", "depth-anything-v2-small", "--input-size", "28")
    assert r.exit_code == 0, r.output
    meta = json.loads(ws.priors_meta_json.read_text())
    assert meta["weights"].endswith("0123abcd")
    h_in, w_in = meta["input_size"]                          # processor target overridden
    assert h_in == 28 and w_in % 14 == 0 and w_in < 70
    check_priors(ws, "disparity", False)


def test_missing_weights_fail_fast_subprocess(tmp_path):
    """A fresh process: the documented one-line error, well within 5 s, naming files and model id."""
    ws = make_ws(tmp_path / "ws", n=1)
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {**os.environ, "HF_HUB_CACHE": str(tmp_path / "nocache")}
    import resource
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-m", "tomgs_cli.app", "depth", str(ws.root), "--model",
                        "depth-anything-v2", "--weights", str(empty)], capture_output=True, text=True, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU seconds of the child (imports included): robust to other jobs sharing the cores
    dt = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    assert p.returncode == 1, p.stderr
    err = " ".join(p.stderr.split())
    for s in ("config.json", "preprocessor_config.json", "model.safetensors",
              "depth-anything/Depth-Anything-V2-Small-hf", str(empty)):
        assert s in err, err
    assert dt < 5.0, dt
    assert "Traceback" not in p.stderr


def test_missing_weights_messages(tmp_path, da_dir, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "nocache"))
    ws = make_ws(tmp_path / "ws", n=1)
    t0 = time.perf_counter()
    r = invoke(ws.root, "--model", "zoedepth")                  # nothing in the cache
    assert r.exit_code == 1
    out = " ".join(r.output.split())
    assert "Intel/zoedepth-nyu-kitti" in out and "nocache" in out and "--weights" in out
    part = tmp_path / "partial"
    part.mkdir()
    shutil.copy(da_dir / "config.json", part / "config.json")
    r = invoke(ws.root, "--model", "depth-anything-v2-base", "--weights", part)
    out = " ".join(r.output.split())
    assert r.exit_code == 1 and "missing preprocessor_config.json, model.safetensors" in out
    assert "depth-anything/Depth-Anything-V2-Base-hf" in out
    assert time.perf_counter() - t0 < 5.0
    assert not ws.priors_dir.exists()


def test_wrong_family_and_device(tmp_path, zoe_dir, da_dir):
    ws = make_ws(tmp_path / "ws", n=1)
    r = invoke(ws.root, "--model", "depth-anything-v2", "--weights", zoe_dir)
    assert r.exit_code == 1 and "model_type 'zoedepth'" in r.output
    if not torch.cuda.is_available():
        r = invoke(ws.root, "--model", "depth-anything-v2", "--weights", da_dir, "--device", "cuda")
        assert r.exit_code == 1 and "CUDA is not available" in r.output
    r = invoke(ws.root, "--model", "midas")
    assert r.exit_code == 1 and "unknown model" in r.output


# ------------------------------------------------------------------------------------------
# Metric3D: the real torch.hub source="local" path on a stand-in repository (the real code needs
# mmengine/torchvision and multi-GB checkpoints, unavailable here)
# ------------------------------------------------------------------------------------------
HUBCONF = '''
dependencies = ["torch"]
import torch

class Tiny(torch.nn.Module):
    """Canonical depth = 1 + 100 * gray / 255 (undoes the Metric3D normalisation), so padding and
    resizing errors show up in the output."""
    def __init__(self):
        super().__init__()
        self.mean = torch.nn.Parameter(torch.tensor([123.675, 116.28, 103.53]).view(1, 3, 1, 1))
        self.std = torch.nn.Parameter(torch.tensor([58.395, 57.12, 57.375]).view(1, 3, 1, 1))
    def inference(self, data):
        x = data["input"] * self.std + self.mean
        d = 1 + 100 * x[:, :1] / 255.0
        return d, torch.ones_like(d), {}

def metric3d_vit_small(pretrain=False, **kwargs):
    assert not pretrain
    return Tiny()
'''


def test_metric3d_local_hub(tmp_path):
    repo = tmp_path / "Metric3D"
    repo.mkdir()
    (repo / "hubconf.py").write_text(HUBCONF)
    ns: dict = {}
    exec(HUBCONF, ns)
    ckpt = tmp_path / "metric_depth_vit_small_800k.pth"
    torch.save({"model_state_dict": ns["Tiny"]().state_dict()}, ckpt)
    ws = make_ws(tmp_path / "ws")
    r = invoke(ws.root, "--model", "metric3d", "--weights", ckpt, "--code", repo, "--batch", "2")
    assert r.exit_code == 0, r.output
    maps = check_priors(ws, "depth", True)
    from tomgs_formats.images import read_image
    from tomgs_recon.depth.metric3d import fit_scale
    s = fit_scale(H, W, (616, 1064))
    gray = read_image(ws.enhanced_frame(1)).astype(np.float32)
    expect = (1 + 100 * gray / 255.0) * (150.0 * s / 1000.0)   # de-canonical with the working fx
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(maps[1][inner] - expect[inner]).mean() < 0.02 * expect.mean()
    meta = json.loads(ws.priors_meta_json.read_text())
    assert meta["model"] == "metric3d-vit-small" and meta["weights_sha1"] == files_sha1([ckpt])


def test_metric3d_missing_paths(tmp_path):
    ws = make_ws(tmp_path / "ws", n=1)
    r = invoke(ws.root, "--model", "metric3d")
    assert r.exit_code == 1 and "metric_depth_vit_small_800k.pth" in r.output
    r = invoke(ws.root, "--model", "metric3d-vit-large", "--weights", tmp_path)
    out = " ".join(r.output.split())
    assert r.exit_code == 1 and "metric_depth_vit_large_800k.pth not found" in out and "JUGGHM/Metric3D" in out
    ckpt = tmp_path / "metric_depth_vit_small_800k.pth"
    ckpt.write_bytes(b"x")
    r = invoke(ws.root, "--model", "metric3d", "--weights", ckpt, "--code", tmp_path / "nocode")
    out = " ".join(r.output.split())
    assert r.exit_code == 1 and "hubconf.py" in out and "YvanYin/Metric3D" in out
