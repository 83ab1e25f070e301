"""Evaluation cores: ATE equals evo's ape, Umeyama, PSNR/SSIM hand values, LPIPS loading."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from tomgs_recon.evaluation.ate import ate
from tomgs_recon.evaluation.image_metrics import SSIM_C1, SSIM_C2, psnr, ssim, ssim_map
from tomgs_formats.weights import LPIPS_BACKBONE_FILE, LPIPS_LINEAR_FILE
from tomgs_recon.evaluation import lpips as lp
from tomgs_recon.stages.eval import load_lpips
from tomgs_recon.geometry.align import associate, umeyama
from tomgs_recon.geometry.camera import matrix_to_quat_wxyz


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = _rot([1, 2, 3], 0.7)
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R2, t2 = umeyama(src, dst)
    assert s == pytest.approx(2.5, rel=1e-10)
    assert np.allclose(R2, R, atol=1e-10)
    assert np.allclose(t2, [1.0, -2.0, 0.5], atol=1e-10)
    s, _, _ = umeyama(src, dst, with_scale=False)
    assert s == 1.0


def test_ate_equals_evo_ape():
    evo_traj = pytest.importorskip("evo.core.trajectory")
    from evo import main_ape
    from evo.core.metrics import PoseRelation

    rng = np.random.default_rng(1)
    n = 120
    t = np.arange(n) * 0.05
    ref = np.stack([np.cos(t), np.sin(t) * 0.5, 0.1 * t], 1)
    R = _rot([0.3, -1, 0.2], 0.4)
    est = (ref @ R.T) / 2.7 + np.array([0.3, 0.1, -0.2]) + rng.normal(scale=0.01, size=ref.shape)
    q = matrix_to_quat_wxyz(np.repeat(np.eye(3)[None], n, 0))
    tr_ref = evo_traj.PoseTrajectory3D(positions_xyz=ref, orientations_quat_wxyz=q, timestamps=t)
    tr_est = evo_traj.PoseTrajectory3D(positions_xyz=est, orientations_quat_wxyz=q, timestamps=t)
    res = main_ape.ape(tr_ref, copy.deepcopy(tr_est), pose_relation=PoseRelation.translation_part,
                       align=True, correct_scale=True)
    ours = ate(est, ref, align="sim3")
    assert ours.rmse == pytest.approx(res.stats["rmse"], abs=1e-6)
    assert ours.max == pytest.approx(res.stats["max"], abs=1e-6)
    assert ours.scale == pytest.approx(2.7, rel=0.02)


def test_associate_matches_nearest_within_tolerance():
    t_ref = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    t_est = np.array([0.004, 0.1995, 0.26, 0.401])
    ie, ir = associate(t_est, t_ref, max_diff=0.01)
    assert ie.tolist() == [0, 1, 3] and ir.tolist() == [0, 2, 4]


def test_psnr_hand_value():
    a = np.full((16, 16), 0.5)
    assert psnr(a + 0.1, a) == pytest.approx(20.0, abs=1e-9)   # MSE 0.01 -> 20 dB
    assert psnr(a, a) == float("inf")
    m = np.zeros((16, 16), bool); m[:4] = True
    b = a.copy(); b[4:] = 0.0
    assert psnr(b, a, mask=m) == float("inf")


def test_ssim_hand_values():
    rng = np.random.default_rng(2)
    x = rng.random((40, 40))
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-12)
    a, b = np.full((40, 40), 0.6), np.full((40, 40), 0.3)
    centre = ssim_map(a, b)[20, 20]   # constant images: only the luminance term differs
    expect = (2 * 0.6 * 0.3 + SSIM_C1) / (0.6 ** 2 + 0.3 ** 2 + SSIM_C1) * (SSIM_C2 / SSIM_C2)
    assert centre == pytest.approx(expect, rel=1e-9)
    assert ssim(x, np.clip(x + rng.normal(scale=0.2, size=x.shape), 0, 1)) < 0.9


def test_lpips_unavailable_without_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("TOMGS_LPIPS_DIR", str(tmp_path))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    model, reason = load_lpips()
    assert model is None and LPIPS_BACKBONE_FILE in reason


def test_lpips_loads_local_weights(tmp_path, monkeypatch):
    torch.manual_seed(0)
    ref = lp.AlexLPIPS()
    backbone = {f"features.{k}": v for k, v in ref.features.state_dict().items()}
    backbone["classifier.1.weight"] = torch.zeros(2, 2)       # torchvision files carry a classifier too
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate(lp._CHANNELS)}
    torch.save(backbone, tmp_path / LPIPS_BACKBONE_FILE)
    torch.save(linear, tmp_path / LPIPS_LINEAR_FILE)
    monkeypatch.setenv("TOMGS_LPIPS_DIR", str(tmp_path))
    model, reason = load_lpips()
    assert model is not None, reason
    assert torch.equal(model.lins[3].weight, linear["lin3.model.1.weight"])
    rng = np.random.default_rng(3)
    x = rng.random((64, 64))
    assert lp.lpips_distance(model, x, x) == pytest.approx(0.0, abs=1e-7)
    assert lp.lpips_distance(model, x, rng.random((64, 64))) > 0.0
    # a corrupt linear file is reported, never replaced by random weights
    torch.save({"bogus": torch.zeros(1)}, tmp_path / LPIPS_LINEAR_FILE)
    model, reason = load_lpips()
    assert model is None and "unusable" in reason
