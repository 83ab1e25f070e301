"""``droid`` update operator: the DROID-SLAM learned ConvGRU operator (paper Sec. II-A) on top of
:mod:`tomgs_recon.tracking.droid_net`, for users who have the public ``droid.pth``.

* :func:`load_droid_weights` - strip ``module.``, slice the two heads to 2 outputs, strict load
  (docs/odometry.md §2.2).
* :func:`droid_normalize` - DROID's input normalisation (RGB, /255, ImageNet mean/std; docs/odometry.md §2.3).
  Enhanced thermal frames are 8-bit gray, replicated into three channels as the thermal forks do.
* :func:`droid_image_size` / :func:`droid_resize` - DROID's sizing (area ~384x512, aspect kept,
  crop bottom/right to multiples of 8, intrinsics scaled). The tracker's working resolution
  (320x256) is already a multiple of 8, so by default frames go to the network as they are and
  these helpers are only used when a caller asks for DROID-native sizing.
* :class:`DroidOperator` - :class:`~tomgs_recon.tracking.operator.UpdateOperator` that caches
  features per frame, builds correlation pyramids per edge lazily, keeps a hidden state and the
  last target per edge, and returns ``target = coords1 + delta``, ``weight`` (sigmoid head) and the
  GraphAgg damping ``eta`` of each edge's source frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from tomgs_recon.errors import InputError, MissingWeightsError
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.tracking.droid_net import (UPSAMPLE, DroidNet, all_pairs_correlation,
                                            convex_upsample, correlation_lookup,
                                            correlation_pyramid)
from tomgs_recon.tracking.operator import UpdateOperator, UpdateOut

IMAGENET_MEAN = (0.485, 0.456, 0.406)   # docs/odometry.md §2.3 (RGB order)
IMAGENET_STD = (0.229, 0.224, 0.225)
DROID_AREA = 384 * 512                  # docs/odometry.md §2.3, demo image_stream target area
SLICED_HEADS = ("update.weight.2.weight", "update.weight.2.bias",
                "update.delta.2.weight", "update.delta.2.bias")
WEIGHTS_HINT = "droid.pth (from the DROID-SLAM release page, github.com/princeton-vl/DROID-SLAM)"


# ---------------------------------------------------------------------------------------------
# checkpoint
# ---------------------------------------------------------------------------------------------
def prepare_droid_state_dict(state: dict) -> dict:
    """DROID's ``load_weights`` preprocessing (docs/odometry.md §2.2): strip the DataParallel prefix
    ``module.`` and keep the first 2 output channels of ``update.{weight,delta}.2.*``."""
    out = {}
    for k, v in state.items():
        k = k[len("module."):] if k.startswith("module.") else k
        out[k] = v[:2] if k in SLICED_HEADS else v
    return out


def _fmt_shape(t) -> str:
    return "[" + ",".join(str(s) for s in t.shape) + "]"


def check_state_dict(state: dict, model: torch.nn.Module, source: str = "checkpoint",
                     show: int = 4) -> None:
    """Raise one-line :class:`InputError` listing a few missing / unexpected / mis-shaped keys."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shaped = [f"{k} {_fmt_shape(state[k])} expected {_fmt_shape(expected[k])}"
              for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    parts = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", shaped)):
        if items:
            more = f", ... +{len(items) - show}" if len(items) > show else ""
            parts.append(f"{len(items)} {label} ({', '.join(items[:show])}{more})")
    if parts:
        raise InputError(f"{source} does not match the DROID-SLAM network layout: " + "; ".join(parts))


def load_droid_weights(path: str | Path, device: str | torch.device = "cpu") -> DroidNet:
    """Build :class:`DroidNet` and strictly load ``droid.pth`` into it (eval mode, on ``device``)."""
    p = Path(path)
    if not p.is_file():
        raise MissingWeightsError(f"DROID weights not found at {p}: download {WEIGHTS_HINT} and pass --weights PATH")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt / not a torch file
        raise InputError(f"cannot read DROID weights {p}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise InputError(f"DROID weights {p} are not a state_dict of tensors")
    state = prepare_droid_state_dict(state)
    net = DroidNet()
    check_state_dict(state, net, source=f"DROID weights {p}")
    net.load_state_dict(state, strict=True)
    return net.to(device).eval()


# ---------------------------------------------------------------------------------------------
# input normalisation and sizing
# ---------------------------------------------------------------------------------------------
def droid_normalize(images_u8: np.ndarray, bgr: bool = True) -> torch.Tensor:
    """DROID input normalisation (docs/odometry.md §2.3): uint8 ``[n,H,W]`` gray (replicated to 3
    channels) or ``[n,H,W,3]`` (BGR as OpenCV reads it when ``bgr``) -> float32 ``[n,3,H,W]`` RGB,
    divided by 255, minus ImageNet mean, over ImageNet std."""
    a = np.asarray(images_u8)
    if a.dtype != np.uint8:
        raise InputError(f"DROID operator needs 8-bit enhanced frames, got dtype {a.dtype}")
    if a.ndim == 3:
        a = np.repeat(a[..., None], 3, axis=-1)
    elif a.ndim != 4 or a.shape[-1] != 3:
        raise InputError(f"DROID operator needs images [n,H,W] or [n,H,W,3], got shape {a.shape}")
    if bgr:
        a = a[..., ::-1]
    x = torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


@dataclass(frozen=True)
class DroidSize:
    """Result of DROID's sizing rule for one input size."""

    resize_w: int
    """size after resizing to ~DROID_AREA with the aspect kept"""
    resize_h: int
    crop_w: int
    """after cropping bottom/right to multiples of 8"""
    crop_h: int


def droid_image_size(width: int, height: int, area: int = DROID_AREA) -> DroidSize:
    """DROID's sizing (docs/odometry.md §2.3): scale both sides by sqrt(area / (W*H)) (truncated to
    int), then crop bottom/right to multiples of 8."""
    s = np.sqrt(area / float(width * height))
    w1, h1 = int(width * s), int(height * s)
    return DroidSize(w1, h1, w1 - w1 % UPSAMPLE, h1 - h1 % UPSAMPLE)


def droid_resize(images_u8: np.ndarray, camera: PinholeCamera, area: int = DROID_AREA,
                 convention: str = "project") -> tuple[np.ndarray, PinholeCamera]:
    """Resize frames ``[n,H,W(,3)]`` and intrinsics by DROID's rule (docs/odometry.md §2.3).

    ``convention="droid"`` scales fx, cx by w1/w0 and fy, cy by h1/h0 as DROID does;
    ``"project"`` (default) uses the pixel-centre rule of :mod:`tomgs_recon.geometry.camera`
    (cx' = (cx + 0.5) s - 0.5). Cropping bottom/right leaves cx, cy unchanged. Not used at the
    tracker's 320x256 working resolution, which already is a multiple of 8.
    """
    n, h0, w0 = images_u8.shape[:3]
    if (w0, h0) != (camera.width, camera.height):
        raise InputError(f"frames are {w0}x{h0} but the camera is {camera.width}x{camera.height}")
    sz = droid_image_size(w0, h0, area)
    out = np.stack([cv2.resize(im, (sz.resize_w, sz.resize_h), interpolation=cv2.INTER_LINEAR)
                    for im in images_u8])[:, :sz.crop_h, :sz.crop_w]
    sx, sy = sz.resize_w / w0, sz.resize_h / h0
    if convention == "droid":
        cam = PinholeCamera(camera.fx * sx, camera.fy * sy, camera.cx * sx, camera.cy * sy,
                            sz.crop_w, sz.crop_h)
    elif convention == "project":
        c = camera.scaled(sx, sy, width=sz.resize_w, height=sz.resize_h)
        cam = PinholeCamera(c.fx, c.fy, c.cx, c.cy, sz.crop_w, sz.crop_h)
    else:
        raise ValueError(f"unknown convention {convention!r}")
    return out, cam


def droid_grid_intrinsics(camera: PinholeCamera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of the 1/8 grid as DROID uses them: plain K/8 with no half-pixel
    correction (docs/odometry.md §2.3). DROID's stride-8 encoders centre grid cell x on image pixel 8x,
    so this - not ``camera.scaled(1/8)`` (which centres it on 8x + 3.5) - matches the features."""
    return camera.fx / 8.0, camera.fy / 8.0, camera.cx / 8.0, camera.cy / 8.0


# ---------------------------------------------------------------------------------------------
# operator
# ---------------------------------------------------------------------------------------------
@dataclass
class DroidOperatorConfig:
    """Settings of the ``droid`` operator."""

    weights: str | None = None
    """path to droid.pth (required unless a net is passed in)"""
    device: str = "cpu"
    """'cpu' or 'cuda'"""
    motion_clamp: float = 64.0
    """flow-encoder input clamp, docs/odometry.md §2.1 (+-64)"""
    encode_batch: int = 8
    """frames per encoder call (bounds memory)"""
    corr_half: bool = False
    """store correlation pyramids in float16 (DROID does on GPU)"""


@dataclass
class _Edge:
    pyramid: list
    """levels of [1, h*w, h_l, w_l]"""
    net: torch.Tensor
    """[128, h, w] GRU hidden state"""
    target: torch.Tensor
    """[h, w, 2] last target (initially the first reprojection)"""


@dataclass
class _Frame:
    fmap: torch.Tensor
    """[128, h, w] matching features"""
    net: torch.Tensor
    """[128, h, w] tanh(context) - initial hidden state of its edges"""
    inp: torch.Tensor
    """[128, h, w] relu(context) - GRU input of its edges"""
    mask: torch.Tensor | None
    """[h, w] static-mask fraction of each grid cell (None = all valid)"""
    eta: torch.Tensor | None = None
    """[h, w] last GraphAgg damping"""
    upmask: torch.Tensor | None = None
    """[576, h, w] last convex upsampling mask"""


class DroidOperator(UpdateOperator):
    """The DROID-SLAM update operator. ``DroidOperator(cfg)`` loads ``cfg.weights`` strictly;
    ``DroidOperator(cfg, net=...)`` uses a given :class:`DroidNet` (tests, shared networks)."""

    name = "droid"

    def __init__(self, cfg: DroidOperatorConfig | None = None, net: DroidNet | None = None, **kw):
        cfg = cfg if cfg is not None else DroidOperatorConfig(**kw)
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        if net is None:
            if cfg.weights is None:
                raise MissingWeightsError(f"the droid operator needs {WEIGHTS_HINT}: pass --weights PATH")
            net = load_droid_weights(cfg.weights, self.device)
        self.net = net.to(self.device).eval()
        self._frames: dict[int, _Frame] = {}
        self._edges: dict[tuple[int, int], _Edge] = {}
        self._grid: tuple[int, int] | None = None

    # -- frames ---------------------------------------------------------------------------
    @property
    def grid_shape(self) -> tuple[int, int] | None:
        """(h, w) of the 1/8 tracking grid once frames were added."""
        return self._grid

    def add_frames(self, ids: list[int], images_u8: np.ndarray, mask: np.ndarray | None = None) -> None:
        images_u8 = np.asarray(images_u8)
        if images_u8.ndim < 3 or len(ids) != images_u8.shape[0]:
            raise InputError(f"add_frames: {len(ids)} ids for images of shape {images_u8.shape}")
        H, W = images_u8.shape[1:3]
        h, w = H // UPSAMPLE, W // UPSAMPLE
        if h < 8 or w < 8:
            raise InputError(f"frames of {W}x{H} are too small for the DROID operator (at least 64x64)")
        if self._grid is not None and self._grid != (h, w):
            raise InputError(f"frames of {W}x{H} give a {w}x{h} grid, expected {self._grid[1]}x{self._grid[0]}")
        self._grid = (h, w)
        crop = images_u8[:, :h * UPSAMPLE, :w * UPSAMPLE]
        masks = self._pool_mask(mask, len(ids), H, W, h, w)
        bs = max(1, int(self.cfg.encode_batch))
        for s in range(0, len(ids), bs):
            x = droid_normalize(crop[s:s + bs]).to(self.device)
            fmap, net, inp = self.net.encode(x)
            for k in range(x.shape[0]):
                fid = int(ids[s + k])
                self._drop_edges_of({fid})
                self._frames[fid] = _Frame(fmap[k], net[k], inp[k],
                                           None if masks is None else masks[s + k])

    def _pool_mask(self, mask, n, H, W, h, w):
        """Static mask (0 = ignore) -> fraction of valid pixels per grid cell, [n, h, w]."""
        if mask is None:
            return None
        m = np.asarray(mask)
        if m.ndim == 2:
            m = np.broadcast_to(m, (n,) + m.shape)
        if m.shape != (n, H, W):
            raise InputError(f"static mask of shape {m.shape} does not match frames {n}x{H}x{W}")
        m = torch.from_numpy((m[:, :h * UPSAMPLE, :w * UPSAMPLE] != 0).astype(np.float32))
        return torch.nn.functional.avg_pool2d(m[:, None], UPSAMPLE)[:, 0].to(self.device)

    def remove_frames(self, ids: list[int]) -> None:
        ids = {int(i) for i in ids}
        self._drop_edges_of(ids)
        for i in ids:
            self._frames.pop(i, None)

    def _drop_edges_of(self, ids: set[int]) -> None:
        for key in [k for k in self._edges if k[0] in ids or k[1] in ids]:
            del self._edges[key]

    def reset_edges(self, ii: torch.Tensor, jj: torch.Tensor) -> None:
        for i, j in zip(torch.as_tensor(ii).tolist(), torch.as_tensor(jj).tolist()):
            self._edges.pop((int(i), int(j)), None)

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Edges that currently hold a hidden state."""
        return list(self._edges)

    # -- update -----------------------------------------------------------------------------
    def _coords0(self) -> torch.Tensor:
        h, w = self._grid
        y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=self.device),
                              torch.arange(w, dtype=torch.float32, device=self.device), indexing="ij")
        return torch.stack([x, y], dim=-1)

    def _ensure_edges(self, pairs: list[tuple[int, int]], coords1: torch.Tensor) -> None:
        """Create the state of edges seen for the first time (correlation pyramids batched)."""
        first: dict[tuple[int, int], int] = {}
        for e, p in enumerate(pairs):
            if p not in self._edges and p not in first:
                first[p] = e
        new = [(e, p) for p, e in first.items()]
        for s in range(0, len(new), 8):
            chunk = new[s:s + 8]
            f1 = torch.stack([self._frames[i].fmap for _, (i, _) in chunk])
            f2 = torch.stack([self._frames[j].fmap for _, (_, j) in chunk])
            pyr = correlation_pyramid(all_pairs_correlation(f1, f2))
            if self.cfg.corr_half:
                pyr = [lv.half() for lv in pyr]
            for k, (e, (i, j)) in enumerate(chunk):
                self._edges[(i, j)] = _Edge([lv[k:k + 1].clone() for lv in pyr],
                                            self._frames[i].net.clone(), coords1[e].clone())

    @torch.no_grad()
    def step(self, ii: torch.Tensor, jj: torch.Tensor, coords1: torch.Tensor) -> UpdateOut:
        """One GRU update of edges ``ii[e] -> jj[e]`` at reprojections ``coords1`` [E,h,w,2]."""
        ii_l = [int(v) for v in torch.as_tensor(ii).reshape(-1).tolist()]
        jj_l = [int(v) for v in torch.as_tensor(jj).reshape(-1).tolist()]
        if self._grid is None:
            raise ValueError("droid operator: step() before add_frames()")
        h, w = self._grid
        coords1 = torch.as_tensor(coords1, dtype=torch.float32).to(self.device)
        if coords1.shape != (len(ii_l), h, w, 2) or len(jj_l) != len(ii_l):
            raise ValueError(f"droid operator: coords1 {tuple(coords1.shape)} for {len(ii_l)} edges, "
                             f"expected [{len(ii_l)},{h},{w},2]")
        unknown = sorted({i for i in ii_l + jj_l if i not in self._frames})
        if unknown:
            raise ValueError(f"droid operator: frames {unknown[:5]} were never added")
        pairs = list(zip(ii_l, jj_l))
        self._ensure_edges(pairs, coords1)
        states = [self._edges[p] for p in pairs]

        corr = torch.cat([correlation_lookup(st.pyramid, coords1[e:e + 1])
                          for e, st in enumerate(states)]).float()
        net = torch.stack([st.net for st in states])
        inp = torch.stack([self._frames[i].inp for i in ii_l])
        target = torch.stack([st.target for st in states])
        coords0 = self._coords0()
        c = self.cfg.motion_clamp
        motion = torch.cat([coords1 - coords0, target - coords1], dim=-1).permute(0, 3, 1, 2).clamp(-c, c)

        ii_t = torch.tensor(ii_l, device=self.device)
        net, delta, weight, (eta_f, upmask_f, frames, ix) = self.net.update(net, inp, corr, motion, ii_t)
        target = coords1 + delta
        for e, st in enumerate(states):
            st.net = net[e]
            st.target = target[e]
        for r, fid in enumerate(frames.tolist()):
            self._frames[fid].eta = eta_f[r]
            self._frames[fid].upmask = upmask_f[r]
        masks = [self._frames[i].mask for i in ii_l]
        if any(m is not None for m in masks):
            mm = torch.stack([m if m is not None else torch.ones(h, w, device=self.device) for m in masks])
            weight = weight * mm[..., None]
        return UpdateOut(target=target, weight=weight, eta=eta_f[ix])

    # -- extras for the tracker ---------------------------------------------------------------
    def upsample_mask(self, ids: list[int]) -> torch.Tensor:
        """Last GraphAgg upsampling masks [n, 576, h, w] of frames ``ids`` (each must have been
        the source of an edge in some :meth:`step`)."""
        missing = [i for i in ids if self._frames.get(int(i)) is None or self._frames[int(i)].upmask is None]
        if missing:
            raise ValueError(f"droid operator: no upsampling mask yet for frames {missing[:5]}")
        return torch.stack([self._frames[int(i)].upmask for i in ids])

    def upsample_disparity(self, ids: list[int], disp: torch.Tensor) -> torch.Tensor:
        """Convex 8x upsampling (DROID ``upsample_disp``) of grid disparities [n,h,w] -> [n,8h,8w]."""
        d = torch.as_tensor(disp, dtype=torch.float32).to(self.device)
        return convex_upsample(d[..., None], self.upsample_mask(ids))[..., 0]

    def damping(self, ids: list[int]) -> torch.Tensor:
        """Last GraphAgg damping maps ``eta`` [n, h, w] of frames ``ids`` (per source frame, as
        dense BA wants them; :meth:`step` returns the same maps repeated per edge)."""
        missing = [i for i in ids if self._frames.get(int(i)) is None or self._frames[int(i)].eta is None]
        if missing:
            raise ValueError(f"droid operator: no damping yet for frames {missing[:5]}")
        return torch.stack([self._frames[int(i)].eta for i in ids])

    @torch.no_grad()
    def frame_motion(self, a_id: int, img_b: np.ndarray) -> float:
        """DROID's motion-filter distance (docs/odometry.md §2.5): features of ``img_b`` only (fnet), one
        GRU step from registered frame ``a_id`` (its context, identity coordinates, zero motion
        input) and the mean |delta| in grid pixels. Keeps no state."""
        fr = self._frames.get(int(a_id))
        if fr is None:
            raise ValueError(f"droid operator: frame {a_id} was never added")
        h, w = self._grid
        img = np.asarray(img_b)[None, :h * UPSAMPLE, :w * UPSAMPLE]
        if img.shape[1:3] != (h * UPSAMPLE, w * UPSAMPLE):
            raise InputError(f"frame of shape {np.asarray(img_b).shape} is smaller than the {w}x{h} grid")
        fmap_b = self.net.fnet(droid_normalize(img).to(self.device))
        pyr = correlation_pyramid(all_pairs_correlation(fr.fmap[None], fmap_b))
        coords0 = self._coords0()[None]
        corr = correlation_lookup(pyr, coords0)
        motion = torch.zeros(1, 4, h, w, device=self.device)
        _, delta, _, _ = self.net.update(fr.net[None], fr.inp[None], corr, motion)
        return float(delta.norm(dim=-1).mean())
