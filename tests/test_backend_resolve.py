"""One rasterizer policy (``raster.resolve``) for map, render and mesh, exercised with CUDA and
gsplat availability patched, so the GPU path's wiring is checked on every CPU-only run."""
from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_safety import cli, enhanced_ws  # noqa: E402,F401  (fixture)

from tomgs_formats.splat_ply import write_splat_ply  # noqa: E402
from tomgs_formats.workspace import Workspace  # noqa: E402
from tomgs_recon.errors import InputError  # noqa: E402
from tomgs_recon.mapping import raster  # noqa: E402


@pytest.fixture
def fake_gpu(monkeypatch):
    """CUDA reported available and an importable gsplat (no GPU is touched by resolve itself)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", types.ModuleType("gsplat"))


def test_policy_with_a_gpu(fake_gpu):
    assert raster.resolve("auto") == ("gsplat", torch.device("cuda"))
    assert raster.resolve("gsplat") == ("gsplat", torch.device("cuda"))
    assert raster.resolve("torch") == ("torch", torch.device("cuda"))
    assert raster.resolve("cpu") == ("cpu", torch.device("cpu"))
    assert raster.resolve_backend("auto", "cuda") == "gsplat"


def test_policy_with_cuda_but_no_gsplat(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", None)          # import gsplat fails
    assert raster.resolve("auto") == ("cpu", torch.device("cpu"))
    with pytest.raises(InputError, match="gsplat package"):
        raster.resolve("gsplat")


def test_policy_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert raster.resolve("auto") == ("cpu", torch.device("cpu"))
    assert raster.resolve("torch") == ("torch", torch.device("cpu"))
    with pytest.raises(InputError, match="CUDA GPU"):
        raster.resolve("gsplat")
    with pytest.raises(InputError, match="unknown rasterizer backend"):
        raster.resolve("vulkan")


@pytest.fixture
def splat_ws(enhanced_ws, tmp_path) -> Workspace:  # noqa: F811
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(enhanced_ws.root, ws.root)
    rng = np.random.default_rng(0)
    n = 100
    write_splat_ply(ws.splats_ply, rng.normal(0, 0.3, (n, 3)) + [0, 0, 2], np.tile([1.0, 0, 0, 0], (n, 1)),
                    np.full((n, 3), -3.0), np.full(n, 2.0), rng.uniform(0, 1, n))
    ws.keyframes_json.write_text(json.dumps({"keyframes": [{"index": 1}, {"index": 3}]}))
    return ws


def test_render_and_mesh_place_splats_on_the_resolved_device(splat_ws, monkeypatch):
    import tomgs_recon.stages.common as common

    seen = []
    real = common.load_splats

    def spy(ws, device="cpu"):
        seen.append(torch.device(device))
        return real(ws, "cpu")
    for mod in ("tomgs_recon.stages.render", "tomgs_recon.stages.mesh"):
        monkeypatch.setattr(f"{mod}.load_splats", spy)
    assert cli("render", splat_ws.root, "--backend", "cpu").exit_code == 0
    assert seen == [torch.device("cpu")]
    # with a (patched) GPU, auto means gsplat on CUDA: splats go to CUDA before any render
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", types.ModuleType("gsplat"))

    def stop(ws, device="cpu"):
        seen.append(torch.device(device))
        raise InputError("stopped before touching the GPU")
    for mod in ("tomgs_recon.stages.render", "tomgs_recon.stages.mesh"):
        monkeypatch.setattr(f"{mod}.load_splats", stop)
    r = cli("render", splat_ws.root, "--force")
    assert r.exit_code == 1 and "stopped before" in r.output
    r = cli("mesh", splat_ws.root)
    assert r.exit_code == 1 and "stopped before" in r.output, r.output
    assert seen[1:] == [torch.device("cuda"), torch.device("cuda")]


def test_mapper_takes_the_resolved_device(fake_gpu):
    from tomgs_recon.geometry.camera import PinholeCamera
    from tomgs_recon.mapping.mapper import MapConfig, Mapper

    cam = PinholeCamera(40.0, 40.0, 15.5, 11.5, 32, 24)
    imgs = np.zeros((2, 24, 32), np.float32)
    T = np.tile(np.eye(4), (2, 1, 1))
    with pytest.raises((AssertionError, RuntimeError), match="CUDA"):  # CPU torch: CUDA tensors fail
        Mapper(imgs, T, np.ones_like(imgs), np.ones_like(imgs, bool), cam, MapConfig())
