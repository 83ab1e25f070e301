"""DROID network: checkpoint layout, correlation lookup vs brute force, convex upsampling."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tomgs_recon.tracking.droid_net import (DroidNet, all_pairs_correlation, convex_upsample,
                                            correlation_lookup, correlation_pyramid)

# Published layout of droid.pth after stripping "module." and slicing the heads
# (docs/odometry.md §2.2). Every conv has .weight (shape below) and .bias [out].
ENCODER = [
    ("conv1", [32, 3, 7, 7]),
    ("layer1.0.conv1", [32, 32, 3, 3]), ("layer1.0.conv2", [32, 32, 3, 3]),
    ("layer1.1.conv1", [32, 32, 3, 3]), ("layer1.1.conv2", [32, 32, 3, 3]),
    ("layer2.0.conv1", [64, 32, 3, 3]), ("layer2.0.conv2", [64, 64, 3, 3]),
    ("layer2.0.downsample.0", [64, 32, 1, 1]),
    ("layer2.1.conv1", [64, 64, 3, 3]), ("layer2.1.conv2", [64, 64, 3, 3]),
    ("layer3.0.conv1", [128, 64, 3, 3]), ("layer3.0.conv2", [128, 128, 3, 3]),
    ("layer3.0.downsample.0", [128, 64, 1, 1]),
    ("layer3.1.conv1", [128, 128, 3, 3]), ("layer3.1.conv2", [128, 128, 3, 3]),
]
CONVS = (
    [("fnet." + k, s) for k, s in ENCODER] + [("fnet.conv2", [128, 128, 1, 1])]
    + [("cnet." + k, s) for k, s in ENCODER] + [("cnet.conv2", [256, 128, 1, 1])]
    + [
        ("update.corr_encoder.0", [128, 196, 1, 1]), ("update.corr_encoder.2", [128, 128, 3, 3]),
        ("update.flow_encoder.0", [128, 4, 7, 7]), ("update.flow_encoder.2", [64, 128, 3, 3]),
        ("update.weight.0", [128, 128, 3, 3]), ("update.weight.2", [2, 128, 3, 3]),
        ("update.delta.0", [128, 128, 3, 3]), ("update.delta.2", [2, 128, 3, 3]),
        ("update.gru.convz", [128, 448, 3, 3]), ("update.gru.convr", [128, 448, 3, 3]),
        ("update.gru.convq", [128, 448, 3, 3]),
        ("update.gru.w", [128, 128, 1, 1]), ("update.gru.convz_glo", [128, 128, 1, 1]),
        ("update.gru.convr_glo", [128, 128, 1, 1]), ("update.gru.convq_glo", [128, 128, 1, 1]),
        ("update.agg.conv1", [128, 128, 3, 3]), ("update.agg.conv2", [128, 128, 3, 3]),
        ("update.agg.eta.0", [1, 128, 3, 3]), ("update.agg.upmask.0", [576, 128, 1, 1]),
    ]
)
EXPECTED = {}
for _name, _shape in CONVS:
    EXPECTED[_name + ".weight"] = tuple(_shape)
    EXPECTED[_name + ".bias"] = (_shape[0],)


def _count(prefix: str) -> int:
    return sum(math.prod(s) for k, s in EXPECTED.items() if k.startswith(prefix))


def test_state_dict_equals_published_layout():
    sd = DroidNet().state_dict()
    assert set(sd) == set(EXPECTED), (sorted(set(sd) ^ set(EXPECTED)))[:6]
    for k, v in sd.items():
        assert tuple(v.shape) == EXPECTED[k], k
    assert len(sd) == 102
    # parameter counts of docs/odometry.md §2.2 (fnet 714,560; cnet 731,072; update 2,556,933; ~4.00 M)
    assert _count("fnet.") == 714_560
    assert _count("cnet.") == 731_072
    assert _count("update.") == 2_556_933
    total = sum(v.numel() for v in sd.values())
    assert total == _count("") == 4_002_565
    assert abs(total / 1e6 - 4.00) < 0.005
    assert sum(p.numel() for p in DroidNet().parameters()) == total   # no hidden buffers


def test_encoder_output_sizes():
    net = DroidNet().eval()
    x = torch.randn(2, 3, 64, 80)
    fmap, h, inp = net.encode(x)
    assert fmap.shape == (2, 128, 8, 10) and h.shape == inp.shape == (2, 128, 8, 10)
    assert h.abs().max() <= 1 and inp.min() >= 0
    norms = [m for m in net.fnet.modules() if isinstance(m, torch.nn.InstanceNorm2d)]
    assert len(norms) == 15 and not any(m.affine for m in norms)     # stem + 12 blocks + 2 skips
    assert not any(isinstance(m, torch.nn.InstanceNorm2d) for m in net.cnet.modules())


# ---------------------------------------------------------------- brute-force correlation
def _brute_force_lookup(f1, f2, coords, levels=4, r=3):
    """Explicit loops: all-pairs dot products (each feature / 4), 2x2 average pooling of the
    target dims, bilinear sampling with zero outside, channel = level*49 + (dx+3)*7 + (dy+3)."""
    E, C, h, w = f1.shape
    f1 = f1.double().numpy()
    f2 = f2.double().numpy()
    co = coords.double().numpy()
    out = np.zeros((E, levels * (2 * r + 1) ** 2, h, w))
    for e in range(E):
        vol0 = np.zeros((h * w, h, w))
        for y1 in range(h):
            for x1 in range(w):
                for y2 in range(h):
                    for x2 in range(w):
                        vol0[y1 * w + x1, y2, x2] = sum(f1[e, c, y1, x1] / 4 * f2[e, c, y2, x2] / 4 for c in range(C))
        pyr = [vol0]
        for _ in range(levels - 1):
            prev = pyr[-1]
            hh, ww = prev.shape[1] // 2, prev.shape[2] // 2
            nxt = np.zeros((h * w, hh, ww))
            for yy in range(hh):
                for xx in range(ww):
                    nxt[:, yy, xx] = (prev[:, 2 * yy, 2 * xx] + prev[:, 2 * yy + 1, 2 * xx]
                                      + prev[:, 2 * yy, 2 * xx + 1] + prev[:, 2 * yy + 1, 2 * xx + 1]) / 4
            pyr.append(nxt)
        for y1 in range(h):
            for x1 in range(w):
                n = y1 * w + x1
                ch = 0
                for lvl in range(levels):
                    vol = pyr[lvl]
                    hh, ww = vol.shape[1:]
                    for dx in range(-r, r + 1):
                        for dy in range(-r, r + 1):
                            px = co[e, y1, x1, 0] / 2 ** lvl + dx
                            py = co[e, y1, x1, 1] / 2 ** lvl + dy
                            x0, y0 = math.floor(px), math.floor(py)
                            val = 0.0
                            for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                                wgt = (1 - abs(px - cx)) * (1 - abs(py - cy))
                                if 0 <= cx < ww and 0 <= cy < hh:
                                    val += wgt * vol[n, cy, cx]
                            out[e, ch, y1, x1] = val
                            ch += 1
    return out


def test_correlation_lookup_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    E, C, h, w = 2, 3, 9, 11          # levels: 9x11, 4x5, 2x2, 1x1
    f1 = torch.randn(E, C, h, w, generator=g)
    f2 = torch.randn(E, C, h, w, generator=g)
    coords = torch.stack([torch.rand(E, h, w, generator=g) * (w + 6) - 3,
                          torch.rand(E, h, w, generator=g) * (h + 6) - 3], dim=-1)
    coords[0, 0, 0] = torch.tensor([2.0, 5.0])        # integer position
    coords[0, 0, 1] = torch.tensor([-7.5, 40.0])      # far outside -> all zero
    got = correlation_lookup(correlation_pyramid(all_pairs_correlation(f1, f2)), coords)
    ref = _brute_force_lookup(f1, f2, coords)
    assert got.shape == (E, 196, h, w)
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=1e-5, atol=1e-5)
    assert np.all(ref[0, :, 0, 1] == 0) and np.any(ref != 0)


def test_correlation_channel_order_x_slow():
    h, w = 8, 10
    vol = torch.zeros(1, h * w, h, w)
    vol[0, 2 * w + 4, 2, 5] = 1.0        # source pixel (x=4, y=2) matches target (x=5, y=2)
    pyr = [vol] + correlation_pyramid(vol)[1:]
    y, x = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    coords = torch.stack([x, y], -1)[None]
    out = correlation_lookup(pyr, coords)
    # dx=+1, dy=0 -> channel (1+3)*7 + (0+3) = 31 at level 0; the transposed order would give 25
    assert out[0, 31, 2, 4] == 1.0
    assert out[0, 25, 2, 4] == 0.0
    assert out[0, :49, 2, 4].sum() == 1.0


# ---------------------------------------------------------------- convex upsampling
def test_convex_upsample_constant_field():
    g = torch.Generator().manual_seed(1)
    h, w = 4, 5
    data = torch.full((2, h, w, 1), 3.25)
    mask = torch.randn(2, 576, h, w, generator=g) * 3
    rep = convex_upsample(data, mask, padding="replicate")
    assert rep.shape == (2, 8 * h, 8 * w, 1)
    torch.testing.assert_close(rep, torch.full_like(rep, 3.25))
    zer = convex_upsample(data, mask)                    # DROID: zero padding at the border
    torch.testing.assert_close(zer[:, 8:-8, 8:-8], torch.full_like(zer[:, 8:-8, 8:-8], 3.25))
    assert (zer[:, :8] < 3.25 - 1e-4).any()               # border blocks lose outside weight
    centre = torch.full((2, 9, 8, 8, h, w), -1e4)
    centre[:, 4] = 0.0                                   # all weight on the cell itself
    zc = convex_upsample(data, centre.reshape(2, 576, h, w))
    torch.testing.assert_close(zc, torch.full_like(zc, 3.25))


def test_convex_upsample_layout():
    h, w = 3, 4
    data = torch.arange(h * w, dtype=torch.float32).reshape(1, h, w, 1)
    m = torch.full((1, 9, 8, 8, h, w), -1e4)
    m[:, 4] = 0.0
    m[:, 4, 0, 7] = -1e4
    m[:, 5, 0, 7] = 0.0      # sub-pixel (sy=0, sx=7) takes the right-hand neighbour (k=5)
    up = convex_upsample(data, m.reshape(1, 576, h, w))[0, ..., 0]
    assert up[8 * 1 + 0, 8 * 1 + 7] == data[0, 1, 2, 0]
    assert up[8 * 1 + 7, 8 * 1 + 0] == data[0, 1, 1, 0]
    assert up[8 * 2 + 3, 8 * 0 + 3] == data[0, 2, 0, 0]
