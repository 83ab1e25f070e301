"""DROID operator: strict checkpoint loading, input normalisation and sizing, end-to-end forward."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tomgs_recon.errors import InputError, MissingWeightsError
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.tracking.droid_net import DroidNet
from tomgs_recon.tracking.droid_operator import (DroidOperator, DroidOperatorConfig,
                                                 droid_grid_intrinsics, droid_image_size, droid_normalize, droid_resize,
                                                 load_droid_weights)
from tomgs_recon.tracking.operator import UpdateOperator

HEADS = ("update.weight.2.weight", "update.weight.2.bias", "update.delta.2.weight", "update.delta.2.bias")


def _dataparallel_checkpoint(path, extra_channels=3, seed=0):
    """A checkpoint saved the DataParallel way: 'module.' prefixes, heads with 3 outputs."""
    torch.manual_seed(seed)
    sd = DroidNet().state_dict()
    for k in HEADS:
        shape = (extra_channels,) + tuple(sd[k].shape[1:])
        sd[k] = torch.randn(shape)
    ck = {"module." + k: v for k, v in sd.items()}
    torch.save(ck, path)
    return ck


def test_load_dataparallel_checkpoint_strict(tmp_path):
    p = tmp_path / "droid.pth"
    ck = _dataparallel_checkpoint(p)
    assert ck["module.update.weight.2.weight"].shape == (3, 128, 3, 3)
    net = load_droid_weights(p, "cpu")
    sd = net.state_dict()
    for k in HEADS:
        assert sd[k].shape[0] == 2
        torch.testing.assert_close(sd[k], ck["module." + k][:2], rtol=0, atol=0)
    for k, v in sd.items():
        torch.testing.assert_close(v, ck["module." + k][: v.shape[0]], rtol=0, atol=0)
    assert not net.training


def test_missing_weights_message(tmp_path):
    with pytest.raises(MissingWeightsError) as ei:
        load_droid_weights(tmp_path / "nope" / "droid.pth")
    msg = str(ei.value)
    assert "droid.pth" in msg and "DROID-SLAM" in msg and "\n" not in msg
    with pytest.raises(MissingWeightsError, match="droid.pth"):
        DroidOperator(DroidOperatorConfig(weights=None))


def test_wrong_keys_and_shapes_rejected(tmp_path):
    p = tmp_path / "droid.pth"
    ck = _dataparallel_checkpoint(p)
    bad = dict(ck)
    bad["module.fnet.conv1x.weight"] = bad.pop("module.fnet.conv1.weight")
    torch.save(bad, p)
    with pytest.raises(InputError) as ei:
        load_droid_weights(p)
    msg = str(ei.value)
    assert "fnet.conv1.weight" in msg and "fnet.conv1x.weight" in msg and "\n" not in msg
    assert "1 missing" in msg and "1 unexpected" in msg

    bad = dict(ck)
    bad["module.cnet.conv2.weight"] = torch.zeros(128, 128, 1, 1)
    torch.save(bad, p)
    with pytest.raises(InputError, match=r"cnet\.conv2\.weight \[128,128,1,1\] expected \[256,128,1,1\]"):
        load_droid_weights(p)

    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pth"):
        load_droid_weights(tmp_path / "junk.pth")


def test_normalisation_gray_and_bgr():
    gray = np.array([[[0, 255]]], dtype=np.uint8)                   # [1,1,2]
    x = droid_normalize(gray)
    mean = np.array([0.485, 0.456, 0.406])
    std = np.array([0.229, 0.224, 0.225])
    assert x.shape == (1, 3, 1, 2)
    np.testing.assert_allclose(x[0, :, 0, 0].numpy(), -mean / std, rtol=1e-6)
    np.testing.assert_allclose(x[0, :, 0, 1].numpy(), (1 - mean) / std, rtol=1e-6)
    bgr = np.zeros((1, 1, 1, 3), np.uint8)
    bgr[..., 0] = 255                                               # blue in OpenCV order
    y = droid_normalize(bgr)
    np.testing.assert_allclose(y[0, :, 0, 0].numpy(), (np.array([0, 0, 1]) - mean) / std, rtol=1e-6)
    with pytest.raises(InputError, match="8-bit"):
        droid_normalize(gray.astype(np.uint16))


def test_droid_sizing():
    s = droid_image_size(640, 512)
    assert (s.resize_w, s.resize_h, s.crop_w, s.crop_h) == (495, 396, 488, 392)
    assert droid_image_size(512, 384) == droid_image_size(512, 384, 384 * 512)
    assert (droid_image_size(512, 384).crop_w, droid_image_size(512, 384).crop_h) == (512, 384)
    cam = PinholeCamera(404.98, 405.0, 320.0, 256.0, 640, 512)
    imgs = np.random.default_rng(0).integers(0, 255, (2, 512, 640), dtype=np.uint8)
    out, c = droid_resize(imgs, cam, convention="droid")
    assert out.shape == (2, 392, 488) and (c.width, c.height) == (488, 392)
    assert c.fx == pytest.approx(404.98 * 495 / 640) and c.cy == pytest.approx(256.0 * 396 / 512)
    _, c2 = droid_resize(imgs, cam)                                 # project pixel-centre rule
    assert c2.cx == pytest.approx((320.0 + 0.5) * 495 / 640 - 0.5)
    assert droid_grid_intrinsics(cam) == pytest.approx((404.98 / 8, 405.0 / 8, 40.0, 32.0))


def _frames(n=3, H=64, W=80, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(H + 8, W + 8))
    import cv2
    base = cv2.GaussianBlur(base, (0, 0), 2.0)
    base = (base - base.min()) / (base.max() - base.min()) * 255
    return np.stack([base[k:k + H, 2 * k:2 * k + W] for k in range(n)]).astype(np.uint8)


def _operator(seed=0):
    torch.manual_seed(seed)
    op = DroidOperator(DroidOperatorConfig(device="cpu"), net=DroidNet())
    assert isinstance(op, UpdateOperator) and op.name == "droid"
    return op


def test_random_weight_forward_end_to_end():
    op = _operator()
    imgs = _frames()
    op.add_frames([0, 1, 2], imgs)
    h, w = op.grid_shape
    assert (h, w) == (8, 10)
    ii = torch.tensor([0, 1, 1, 2, 0])
    jj = torch.tensor([1, 0, 2, 1, 2])
    y, x = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    coords1 = torch.stack([x, y], -1)[None].repeat(5, 1, 1, 1) + 0.3
    o1 = op.step(ii, jj, coords1)
    assert o1.target.shape == (5, h, w, 2) and o1.weight.shape == (5, h, w, 2) and o1.eta.shape == (5, h, w)
    for t in (o1.target, o1.weight, o1.eta):
        assert torch.isfinite(t).all()
    assert (o1.weight > 0).all() and (o1.weight < 1).all() and (o1.eta > 0).all()
    torch.testing.assert_close(o1.eta[0], o1.eta[4])                # same source frame 0
    assert sorted(op.edges) == sorted(zip(ii.tolist(), jj.tolist()))
    o2 = op.step(ii, jj, coords1)                                   # hidden state + target carried
    assert torch.isfinite(o2.target).all()
    assert not torch.allclose(o1.target, o2.target)
    op.reset_edges(ii, jj)                                          # fresh state -> same as first
    o3 = op.step(ii, jj, coords1)
    torch.testing.assert_close(o3.target, o1.target)
    up = op.upsample_disparity([0, 1], torch.ones(2, h, w))
    assert up.shape == (2, 64, 80)
    torch.testing.assert_close(up[:, 8:-8, 8:-8], torch.ones(2, 48, 64))
    op.remove_frames([2])
    assert sorted(op.edges) == [(0, 1), (1, 0)]
    with pytest.raises(ValueError, match="never added"):
        op.step(torch.tensor([0]), torch.tensor([2]), coords1[:1])


def test_heads_define_target_weight_eta():
    """target = coords1 + delta head, weight = sigmoid head, eta = 0.01 softplus (GraphAgg)."""
    op = _operator(1)
    u = op.net.update
    with torch.no_grad():
        u.delta[2].weight.zero_(); u.delta[2].bias.copy_(torch.tensor([0.5, -0.25]))
        u.weight[2].weight.zero_(); u.weight[2].bias.copy_(torch.tensor([0.0, 2.0]))
        u.agg.eta[0].weight.zero_(); u.agg.eta[0].bias.fill_(1.5)
    imgs = _frames(2, 64, 72)
    mask = np.ones((64, 72), np.uint8)
    mask[:, :16] = 0                                                # ignore 2 left grid columns
    op.add_frames([5, 7], imgs, mask=mask)
    coords1 = torch.rand(2, 8, 9, 2) * 6
    out = op.step(torch.tensor([5, 7]), torch.tensor([7, 5]), coords1)
    torch.testing.assert_close(out.target, coords1 + torch.tensor([0.5, -0.25]))
    sig2 = float(torch.sigmoid(torch.tensor(2.0)))
    torch.testing.assert_close(out.weight[:, :, 2:], torch.tensor([0.5, sig2]).expand(2, 8, 7, 2))
    assert (out.weight[:, :, :2] == 0).all()
    eta = 0.01 * float(torch.nn.functional.softplus(torch.tensor(1.5)))
    torch.testing.assert_close(out.eta, torch.full((2, 8, 9), eta))
    with pytest.raises(InputError, match="64x64"):
        op.add_frames([9], np.zeros((1, 48, 64), np.uint8))


def test_operator_loads_weights_from_config(tmp_path):
    p = tmp_path / "droid.pth"
    ck = _dataparallel_checkpoint(p, seed=3)
    op = DroidOperator(DroidOperatorConfig(weights=str(p)))
    torch.testing.assert_close(op.net.state_dict()["update.delta.2.bias"], ck["module.update.delta.2.bias"][:2])


def test_frame_motion_and_damping():
    op = _operator(2)
    u = op.net.update
    with torch.no_grad():
        u.delta[2].weight.zero_(); u.delta[2].bias.copy_(torch.tensor([3.0, 4.0]))
    imgs = _frames(2)
    op.add_frames([0, 1], imgs)
    assert op.frame_motion(0, imgs[1]) == pytest.approx(5.0)        # mean |delta| in grid px
    assert op.edges == []                                           # motion filter keeps no state
    with pytest.raises(ValueError, match="no damping"):
        op.damping([0])
    h, w = op.grid_shape
    out = op.step(torch.tensor([0, 0, 1]), torch.tensor([1, 1, 0]), torch.zeros(3, h, w, 2))
    eta = op.damping([1, 0])
    torch.testing.assert_close(eta[1], out.eta[0])
    torch.testing.assert_close(eta[0], out.eta[2])


def test_tracker_factory_builds_droid_operator(tmp_path):
    """The tracker selects operators by name (tio.make_operator): droid + --weights loads strictly."""
    from tomgs_recon.tracking.tio import TrackerConfig, make_operator
    p = tmp_path / "droid.pth"
    _dataparallel_checkpoint(p, seed=4)
    op = make_operator(TrackerConfig(operator="droid", weights=str(p), device="cpu"))
    assert isinstance(op, DroidOperator) and op.name == "droid"
    with pytest.raises(MissingWeightsError, match="droid.pth"):
        make_operator(TrackerConfig(operator="droid", weights=None))
