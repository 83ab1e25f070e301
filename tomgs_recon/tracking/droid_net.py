"""The DROID-SLAM update network, written for this project from the published architecture facts
(docs/odometry.md §2.1-2.2), with a state_dict layout that strictly loads the
public ``droid.pth`` (after :func:`tomgs_recon.tracking.droid_operator.load_droid_weights` strips
``module.`` and slices the heads).

Pieces (all pure torch, CPU or CUDA, no custom kernels):

* :class:`BasicEncoder` - 7x7/2 stem, three stages of two residual blocks (32, 64, 128 channels,
  strides 1, 2, 2) and a 1x1 output conv: ``fnet`` (128 outputs, InstanceNorm without affine
  parameters) and ``cnet`` (256 outputs, no norm).
* Correlation: :func:`all_pairs_correlation` (features each divided by 4), :func:`correlation_pyramid`
  (4 levels by 2x2 average pooling of the target dimensions), :func:`correlation_lookup` (radius 3,
  bilinear with zero outside, x-offset as the slow channel index).
* :class:`UpdateModule` - correlation and motion encoders, :class:`ConvGRU` with global context,
  delta and weight heads, :class:`GraphAgg` (damping ``eta`` and the convex upsampling mask).
* :func:`convex_upsample` - 8x convex upsampling of a 1/8 field.

Training-only parts of the original (gradient clipping in backward, dropout) have no effect at
inference and are not reproduced.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

CORR_LEVELS = 4        # pyramid levels (docs/odometry.md §2.1)
CORR_RADIUS = 3        # lookup radius -> 7x7 = 49 samples per level
CORR_CHANNELS = CORR_LEVELS * (2 * CORR_RADIUS + 1) ** 2   # 196
HIDDEN = 128           # GRU hidden / context channels
UPSAMPLE = 8           # grid -> image factor
UPMASK_CHANNELS = UPSAMPLE * UPSAMPLE * 9   # 576


# ---------------------------------------------------------------------------------------------
# encoders
# ---------------------------------------------------------------------------------------------
def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=False)   # no parameters, no buffers
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}")


class ResidualBlock(nn.Module):
    """Two 3x3 convs (first one strided), each followed by norm + ReLU; 1x1 strided projection
    (``downsample.0``) on the skip path when the shape changes; ReLU after the sum."""

    def __init__(self, cin: int, cout: int, norm: str, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1 = _norm(norm, cout)
        self.norm2 = _norm(norm, cout)
        self.relu = nn.ReLU(inplace=True)
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), _norm(norm, cout))
        else:
            self.downsample = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """Image [N,3,H,W] (DROID-normalised) -> features [N,out,H/8,W/8] (docs/odometry.md §2.1)."""

    def __init__(self, out_dim: int, norm: str):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 32, 7, stride=2, padding=3)
        self.norm1 = _norm(norm, 32)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(ResidualBlock(32, 32, norm, 1), ResidualBlock(32, 32, norm, 1))
        self.layer2 = nn.Sequential(ResidualBlock(32, 64, norm, 2), ResidualBlock(64, 64, norm, 1))
        self.layer3 = nn.Sequential(ResidualBlock(64, 128, norm, 2), ResidualBlock(128, 128, norm, 1))
        self.conv2 = nn.Conv2d(128, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)


# ---------------------------------------------------------------------------------------------
# correlation
# ---------------------------------------------------------------------------------------------
def all_pairs_correlation(fmap1: torch.Tensor, fmap2: torch.Tensor) -> torch.Tensor:
    """All-pairs correlation C[e, n, y, x] = <f1[e,:,n] / 4, f2[e,:,y,x] / 4> (docs/odometry.md §2.1).

    ``fmap1, fmap2``: [E, C, h, w]; returns [E, h*w, h, w] with source pixel n = y1*w + x1.
    """
    e, c, h, w = fmap1.shape
    a = (fmap1 / 4.0).reshape(e, c, h * w)
    b = (fmap2 / 4.0).reshape(e, c, fmap2.shape[2] * fmap2.shape[3])
    corr = torch.bmm(a.transpose(1, 2), b)
    return corr.reshape(e, h * w, fmap2.shape[2], fmap2.shape[3])


def correlation_pyramid(corr: torch.Tensor, levels: int = CORR_LEVELS) -> list[torch.Tensor]:
    """Pyramid of the target dimensions by repeated 2x2 average pooling (floor sizes).

    ``corr``: [E, N, h, w] -> list of ``levels`` tensors [E, N, h/2^i, w/2^i].
    """
    e, n, h, w = corr.shape
    cur = corr.reshape(e * n, 1, h, w)
    out = [corr]
    for _ in range(levels - 1):
        cur = F.avg_pool2d(cur, 2, stride=2)
        out.append(cur.reshape(e, n, cur.shape[-2], cur.shape[-1]))
    return out


def lookup_offsets(radius: int = CORR_RADIUS, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(dx, dy) of the (2r+1)^2 samples in the checkpoint's channel order:
    channel = (dx + r) * (2r + 1) + (dy + r), i.e. the x-offset is the slow index."""
    d = torch.arange(-radius, radius + 1, dtype=torch.float32, device=device)
    k = 2 * radius + 1
    return d.repeat_interleave(k), d.repeat(k)


def bilinear_zero(volume: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``volume`` [B, N, H, W] at (x, y) [B, N, S] with zero outside the map
    (each of the four corners contributes only when it lies inside)."""
    b, n, hh, ww = volume.shape
    flat = volume.reshape(b, n, hh * ww)
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = x - x0
    fy = y - y0
    out = torch.zeros_like(x)
    for cx, cy, wgt in ((x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                        (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)):
        inside = (cx >= 0) & (cx <= ww - 1) & (cy >= 0) & (cy <= hh - 1)
        idx = (cy.clamp(0, hh - 1) * ww + cx.clamp(0, ww - 1)).long()
        val = torch.gather(flat, 2, idx)
        out = out + torch.where(inside, val.to(wgt.dtype) * wgt, torch.zeros_like(wgt))
    return out


def correlation_lookup(pyramid: list[torch.Tensor], coords: torch.Tensor,
                       radius: int = CORR_RADIUS) -> torch.Tensor:
    """Correlation features [E, levels*(2r+1)^2, h, w] at ``coords`` [E, h, w, 2] (x, y grid px).

    Level i is sampled at coords / 2^i + (dx, dy) for dx, dy in [-r, r]; channels are level-major,
    then x-offset, then y-offset (docs/odometry.md §2.1).
    """
    e, h, w, _ = coords.shape
    dx, dy = lookup_offsets(radius, coords.device)
    cx = coords[..., 0].reshape(e, h * w, 1)
    cy = coords[..., 1].reshape(e, h * w, 1)
    feats = []
    for i, vol in enumerate(pyramid):
        s = 2.0 ** i
        feats.append(bilinear_zero(vol, cx / s + dx, cy / s + dy))     # [E, h*w, 49]
    out = torch.cat(feats, dim=2)                                         # [E, h*w, 196]
    return out.permute(0, 2, 1).reshape(e, out.shape[2], h, w)


class CorrBlock:
    """Correlation pyramid between the feature maps of one or more edges (i -> j)."""

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, levels: int = CORR_LEVELS,
                 radius: int = CORR_RADIUS):
        self.radius = radius
        self.pyramid = correlation_pyramid(all_pairs_correlation(fmap1, fmap2), levels)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        return correlation_lookup(self.pyramid, coords, self.radius)


# ---------------------------------------------------------------------------------------------
# update operator
# ---------------------------------------------------------------------------------------------
class ConvGRU(nn.Module):
    """Convolutional GRU with a global-context term (docs/odometry.md §2.1): gates see
    [net | inputs] (128 + 320 = 448 channels) plus 1x1 ``conv*_glo`` of the spatial mean of
    sigmoid(w(net)) * net."""

    def __init__(self, hidden: int = HIDDEN, inputs: int = 320):
        super().__init__()
        c = hidden + inputs
        self.convz = nn.Conv2d(c, hidden, 3, padding=1)
        self.convr = nn.Conv2d(c, hidden, 3, padding=1)
        self.convq = nn.Conv2d(c, hidden, 3, padding=1)
        self.w = nn.Conv2d(hidden, hidden, 1)
        self.convz_glo = nn.Conv2d(hidden, hidden, 1)
        self.convr_glo = nn.Conv2d(hidden, hidden, 1)
        self.convq_glo = nn.Conv2d(hidden, hidden, 1)

    def forward(self, net: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, dim=1)
        glo = (torch.sigmoid(self.w(net)) * net).mean(dim=(2, 3), keepdim=True)
        hx = torch.cat([net, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + self.convz_glo(glo))
        r = torch.sigmoid(self.convr(hx) + self.convr_glo(glo))
        q = torch.tanh(self.convq(torch.cat([r * net, x], dim=1)) + self.convq_glo(glo))
        return (1 - z) * net + z * q


def scatter_mean(x: torch.Tensor, index: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean of rows of ``x`` [E, ...] that share ``index`` [E] (values 0..groups-1) -> [groups, ...]."""
    out = torch.zeros((groups,) + tuple(x.shape[1:]), dtype=x.dtype, device=x.device)
    out.index_add_(0, index, x)
    cnt = torch.zeros(groups, dtype=x.dtype, device=x.device).index_add_(
        0, index, torch.ones_like(index, dtype=x.dtype))
    return out / cnt.clamp(min=1).view((groups,) + (1,) * (x.dim() - 1))


class GraphAgg(nn.Module):
    """Aggregates edge hidden states per source frame (scatter mean over edges with the same ii)
    into one damping map ``eta = 0.01 * softplus(.)`` and one 576-channel upsampling mask per frame."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1)
        self.conv2 = nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.eta = nn.Sequential(nn.Conv2d(HIDDEN, 1, 3, padding=1), nn.Softplus())
        self.upmask = nn.Sequential(nn.Conv2d(HIDDEN, UPMASK_CHANNELS, 1))

    def forward(self, net: torch.Tensor, ii: torch.Tensor):
        """``net`` [E,128,h,w], ``ii`` [E] -> (eta [F,h,w], upmask [F,576,h,w], frames [F], ix [E])
        where ``frames`` are the sorted unique sources and ``ix[e]`` the row of edge e's source."""
        frames, ix = torch.unique(ii, return_inverse=True)
        x = self.relu(self.conv1(net))
        x = scatter_mean(x, ix, frames.numel())
        x = self.relu(self.conv2(x))
        eta = 0.01 * self.eta(x)[:, 0]
        return eta, self.upmask(x), frames, ix


class UpdateModule(nn.Module):
    """One DROID update: encodes correlation and motion, steps the GRU, predicts flow revisions
    (``delta``), confidences (``weight``, sigmoid) and the per-frame GraphAgg outputs."""

    def __init__(self):
        super().__init__()
        self.corr_encoder = nn.Sequential(
            nn.Conv2d(CORR_CHANNELS, 128, 1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(inplace=True))
        self.flow_encoder = nn.Sequential(
            nn.Conv2d(4, 128, 7, padding=3), nn.ReLU(inplace=True),
            nn.Conv2d(128, 64, 3, padding=1), nn.ReLU(inplace=True))
        self.weight = nn.Sequential(
            nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 2, 3, padding=1), nn.Sigmoid())
        self.delta = nn.Sequential(
            nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 2, 3, padding=1))
        self.gru = ConvGRU(HIDDEN, 128 + 128 + 64)
        self.agg = GraphAgg()

    def forward(self, net, inp, corr, motion, ii=None):
        """``net, inp`` [E,128,h,w], ``corr`` [E,196,h,w], ``motion`` [E,4,h,w] (already clamped).

        Returns ``(net, delta [E,h,w,2], weight [E,h,w,2], agg)`` with ``agg`` the
        :class:`GraphAgg` tuple when ``ii`` is given, else None.
        """
        c = self.corr_encoder(corr)
        m = self.flow_encoder(motion)
        net = self.gru(net, inp, c, m)
        delta = self.delta(net).permute(0, 2, 3, 1).contiguous()
        weight = self.weight(net).permute(0, 2, 3, 1).contiguous()
        agg = self.agg(net, ii) if ii is not None else None
        return net, delta, weight, agg


class DroidNet(nn.Module):
    """Container whose state_dict matches the (sliced, prefix-stripped) ``droid.pth`` exactly."""

    def __init__(self):
        super().__init__()
        self.fnet = BasicEncoder(128, "instance")
        self.cnet = BasicEncoder(256, "none")
        self.update = UpdateModule()

    @torch.no_grad()
    def encode(self, images: torch.Tensor):
        """DROID-normalised images [N,3,H,W] -> (fmap [N,128,h,w], net = tanh(first 128 context
        channels), inp = relu(last 128))."""
        fmap = self.fnet(images)
        ctx = self.cnet(images)
        return fmap, torch.tanh(ctx[:, :HIDDEN]), torch.relu(ctx[:, HIDDEN:])


# ---------------------------------------------------------------------------------------------
# upsampling
# ---------------------------------------------------------------------------------------------
def convex_upsample(data: torch.Tensor, mask: torch.Tensor, padding: str = "zeros") -> torch.Tensor:
    """Convex 8x upsampling: every full-resolution pixel is a softmax-weighted combination of the
    3x3 grid neighbours of its block (docs/odometry.md §2.1, ``cvx_upsample``).

    ``data`` [B,h,w,D], ``mask`` [B,576,h,w] with channel = k*64 + sy*8 + sx (k the row-major 3x3
    neighbour, (sx, sy) the position inside the 8x8 block) -> [B,8h,8w,D]. ``padding="zeros"`` is
    DROID's behaviour (border blocks lose the weight of outside neighbours); ``"replicate"`` repeats
    edge cells instead.
    """
    b, h, w, d = data.shape
    m = torch.softmax(mask.reshape(b, 1, 9, UPSAMPLE, UPSAMPLE, h, w), dim=2)
    x = data.permute(0, 3, 1, 2)
    if padding == "zeros":
        x = F.pad(x, (1, 1, 1, 1))
    elif padding == "replicate":
        x = F.pad(x, (1, 1, 1, 1), mode="replicate")
    else:
        raise ValueError(f"unknown padding {padding!r}")
    nb = F.unfold(x, 3).reshape(b, d, 9, 1, 1, h, w)
    up = (m * nb).sum(dim=2)                                   # [B, D, 8, 8, h, w]
    up = up.permute(0, 4, 2, 5, 3, 1).reshape(b, UPSAMPLE * h, UPSAMPLE * w, d)
    return up
