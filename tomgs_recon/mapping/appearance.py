"""Per-frame appearance terms: a gain and a bias per mapping view, global or as smooth fields.

Keyframe ``k`` sees the map through

    gray'_k(u) = (1 + a_k(u)) * gray(u) + b_k(u),

with ``a_k``, ``b_k`` bilinear interpolations (OpenCV/torch half-pixel centres) of a grid per
keyframe, optimised with the map and pulled towards identity by :func:`appearance_penalty`. The
mapper centres them (each channel's mean over the keyframes and cells is zero): a uniform change of
all keyframes' gain or bias is exactly a change of the map's gray, so the map carries the overall
level and contrast.

Two models (:attr:`AppearanceConfig.model`):

* ``global`` (default): a 1 x 1 grid, i.e. one gain and one offset per frame, as MonoGS's exposure
  terms. For radiometric mapping (raw counts after NUC, the same radiance from every view) this is
  all the frames need: sensor drift and flat-field steps are global. For 8-bit frames it leaves the
  frames' local tone mapping to the map, which averages it.
* ``grid``: ``cell_px``-pixel cells (16 px: a 16x20 grid at 320x256). An 8-bit thermal frame is a
  *local*, per-frame tone mapping of the radiometric image (Fieldscale's min/max fields over an 8x8
  grid, its EMA, gamma and CLAHE; AGC in general): the same surface gets a different gray level in
  different frames, depending on what else is in the patch. The grids absorb that, so renders with
  them score best against enhanced frames (240-frame bench 31.7 dB, bench/RESULTS.md), but the map
  itself becomes tone-neutral: rendered alone (the PLY) it matches no frame (22.5 dB, below the
  27.4 dB of a static map); a stronger identity prior trades one for the other (weight 20 with
  32-px cells: 27.0 / 25.8 dB).

A frame that is not a keyframe (a held-out view) gets its terms interpolated in time from the two
mapping keyframes around it (:func:`interpolate_grids`): drift and tone mapping change smoothly,
and no pixel of the held-out frame is used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class AppearanceConfig:
    """Per-keyframe appearance terms (see module docstring)."""

    enabled: bool = True
    """per-frame appearance terms on (off: the map alone fits every frame's tone)"""
    model: str = "grid"
    """global: one gain and one offset per frame (sensor drift, flat-field steps; MonoGS-style exposure
    terms), the map alone stays a faithful image of every frame. grid: smooth per-frame fields of cell_px
    cells that also absorb an 8-bit frame's local tone mapping: best held-out renders from enhanced frames,
    but the map alone (the PLY) matches no frame (bench/RESULTS.md, parameter notes)"""
    cell_px: int = 16
    """grid model: cell at full resolution. Fieldscale's fields and CLAHE tiles are bilinear over H/8 x W/8
    patches (32x40 px at 320x256): cells of half that size can follow them; finer cells would fit image
    content rather than tone"""
    lr: float = 2e-3
    """Adam learning rate of the grid values"""
    global_lr: float = 1e-3
    """Adam learning rate of the global model's values per frame. Adam's steps are ~lr whatever the
    gradient, so lr sets their jitter; new keyframes start from the previous one's values, so slow drift
    needs no large steps"""
    weight: float = 1.0
    """weight of the identity prior (mean of a^2 + b^2) in the loss (a larger weight trades held-out PSNR
    for the map alone; bench/RESULTS.md, parameter notes)"""
    sensor_field_px: int = 0
    """>0: a camera-fixed field of these cells shared by every frame, for radiometric targets: gain and
    offset (residual flat-field shading, housing offset that the high-pass NUC leaves) and the shape of the
    offset drift, scaled per frame by one amplitude (a microbolometer's drift grows with housing temperature
    until the next flat-field correction); 0 = none"""

    gain_weight: float = 1.0
    """identity-prior weight of the gain channel relative to the offset's (radiometric maps: 100, a
    microbolometer's drift is an offset; a free gain trades with it)"""

    def __post_init__(self) -> None:
        if self.model not in APPEARANCE_MODELS:
            raise ValueError(f"appearance model {self.model!r}: choose {' or '.join(APPEARANCE_MODELS)}")

    def learning_rate(self) -> float:
        return self.global_lr if self.model == "global" else self.lr


APPEARANCE_MODELS = ("global", "grid")


def appearance_grid_shape(height: int, width: int, cfg: AppearanceConfig) -> tuple[int, int]:
    """Grid of one frame's terms: 1 x 1 (a constant gain and offset) for the global model."""
    return (1, 1) if cfg.model == "global" else grid_shape(height, width, cfg.cell_px)


def grid_shape(height: int, width: int, cell_px: int) -> tuple[int, int]:
    """Grid rows and columns covering a ``height`` x ``width`` image with ``cell_px`` cells."""
    c = max(int(cell_px), 1)
    return max(math.ceil(height / c), 1), max(math.ceil(width / c), 1)


def appearance_fields(grid: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(gain-1, bias) images [H, W] from a grid [2, gh, gw] (bilinear, half-pixel centres), at any
    resolution: the grid lives in normalised image coordinates, so coarse renders share it."""
    f = F.interpolate(grid[None], size=(height, width), mode="bilinear", align_corners=False)[0]
    return f[0], f[1]


def apply_appearance(gray: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``(1 + a) * gray + b`` with the fields of ``grid`` [2, gh, gw] at ``gray``'s size."""
    a, b = appearance_fields(grid.to(gray.dtype), gray.shape[-2], gray.shape[-1])
    return (1.0 + a) * gray + b


def apply_sensor_field(gray: torch.Tensor, field: torch.Tensor, amplitude) -> torch.Tensor:
    """``(1 + A) * gray + B + c * D`` with the camera-fixed field ``field`` [3, fh, fw] (gain-1 A,
    offset B, drift shape D, bilinear at ``gray``'s size) and the frame's drift amplitude ``c``."""
    f = F.interpolate(field[None].to(gray.dtype), size=gray.shape[-2:], mode="bilinear", align_corners=False)[0]
    return (1.0 + f[0]) * gray + f[1] + amplitude * f[2]


def remove_sensor_field(value: np.ndarray, field: np.ndarray, amplitude: float = 0.0) -> np.ndarray:
    """The inverse of :func:`apply_sensor_field` on an image in the map's value (float64 [H, W]):
    ``(value - B - c * D) / (1 + A)``. With ``amplitude`` 0 it removes the sequence-wide part only
    (gain and offset shading at the sequence's mean drift: the mapper centres the amplitudes), i.e.
    the low-frequency flat-field correction one stored field gives every frame of the sequence."""
    v = np.asarray(value, np.float64)
    f = F.interpolate(torch.as_tensor(np.asarray(field, np.float32))[None], size=v.shape, mode="bilinear",
                      align_corners=False)[0].numpy().astype(np.float64)
    return (v - f[1] - float(amplitude) * f[2]) / (1.0 + f[0])


def initial_sensor_field(fh: int, fw: int, device=None, scale: float = 1e-3) -> torch.Tensor:
    """Starting value of the camera-fixed field [3, fh, fw]: zero gain and offset, and a small
    centred radial shape in the drift channel.

    Why not all zero: the drift enters the render as amplitude x shape, and with both zero neither
    gets a gradient (a saddle point), so the drift model would never leave it. A shape of
    ``scale`` (1e-3 of the value range) is far below any drift it is meant to learn."""
    f = torch.zeros(3, fh, fw, device=device)
    if fh * fw > 1:
        v, u = torch.meshgrid(torch.linspace(-1, 1, fh), torch.linspace(-1, 1, fw), indexing="ij")
        r2 = u ** 2 + v ** 2
        f[2] = (scale * (r2 - r2.mean()) / r2.std().clamp_min(1e-12)).to(device)
    return f


def appearance_penalty(grids: torch.Tensor, gain_weight: float = 1.0) -> torch.Tensor:
    """Identity prior: mean of the squared grid values (gain-1 weighted by ``gain_weight``, and bias)
    of the given grids [..., 2, gh, gw]."""
    if gain_weight == 1.0 or grids.dim() < 3:
        return (grids ** 2).mean()
    return 0.5 * (gain_weight * (grids[..., 0, :, :] ** 2).mean() + (grids[..., 1, :, :] ** 2).mean())


def interpolate_grids(grids: np.ndarray, frames: np.ndarray, t: float) -> np.ndarray:
    """Appearance grid [2, gh, gw] at frame index ``t``: linear between the keyframes (``frames``,
    their frame indices, with ``grids`` [K, 2, gh, gw]) just before and after ``t``; the nearest one
    outside their range."""
    frames = np.asarray(frames, np.float64)
    grids = np.asarray(grids)
    if len(frames) == 0:
        raise ValueError("interpolate_grids: no keyframes")
    order = np.argsort(frames)
    f, g = frames[order], grids[order]
    if t <= f[0]:
        return g[0].copy()
    if t >= f[-1]:
        return g[-1].copy()
    j = int(np.searchsorted(f, t, side="right"))
    w = (t - f[j - 1]) / (f[j] - f[j - 1])
    return (1.0 - w) * g[j - 1] + w * g[j]


def drift_segments(frozen) -> np.ndarray:
    """Frame indices where a new flat-field segment starts: the first frame after each run of
    frozen frames (a camera's FFC freezes the stream, then its offset drift starts again)."""
    f = np.asarray(frozen, bool)
    return np.flatnonzero(f[:-1] & ~f[1:]) + 1 if f.size > 1 else np.zeros(0, np.int64)


def terms_in_time(values: np.ndarray, frames, t: float, nearest: int = 6, breaks=()) -> np.ndarray:
    """Per-frame terms at frame index ``t`` from a robust (Theil-Sen: median of the pairwise slopes,
    median intercept, each value independently) line in time through the ``nearest`` mapping frames
    (``frames``, with ``values`` [K, ...]) closest to ``t`` in the same flat-field segment
    (``breaks``: :func:`drift_segments`); it extrapolates before the first and after the last.
    ``nearest`` < 3, or fewer frames in the segment: :func:`interpolate_grids`.

    Why a line rather than the two keyframes around ``t``: a radiometric frame's gain/offset follow
    the sensor's drift, smooth within a segment, but one keyframe whose view is mostly new map
    content can trade its offset with that content (the 240-frame bench: one keyframe 6 counts
    above its neighbours' line, inherited whole by the held-out views next to it). Why robust: such
    a keyframe is often the last one, where a least-squares line through one-sided neighbours
    follows it further than the interpolation would."""
    values = np.asarray(values, np.float64)
    fr = np.asarray(frames, np.float64)
    seg = np.searchsorted(np.asarray(breaks, np.float64), fr, side="right")
    own = seg == np.searchsorted(np.asarray(breaks, np.float64), t, side="right")
    if own.sum() >= 2:
        values, fr = values[own], fr[own]
    if nearest < 3 or len(fr) < 3:
        return interpolate_grids(values, fr, t)
    sel = np.argsort(np.abs(fr - t), kind="stable")[:nearest]
    x, y = fr[sel] - t, values[sel].reshape(len(sel), -1)
    i, j = np.triu_indices(len(sel), 1)
    slope = np.median((y[j] - y[i]) / (x[j] - x[i])[:, None], axis=0)
    return np.median(y - slope * x[:, None], axis=0).reshape(values.shape[1:])


def appearance_at(gray: torch.Tensor, t: float, frames, grids=None, field=None, drift=None,
                  nearest: int = 0, breaks=()) -> torch.Tensor:
    """A render of the map at frame index ``t`` seen through the per-frame terms of the mapping
    frames ``frames``: the camera-fixed ``field`` [3, fh, fw] with its drift amplitude
    (``drift`` [K], interpolated to ``t``), then the appearance grid (``grids`` [K, 2, gh, gw],
    interpolated to ``t``). Either part may be None. ``nearest`` > 0: the terms from
    :func:`terms_in_time` (radiometric maps) instead of linear between the two keyframes around ``t``."""
    def at(v):
        return terms_in_time(v, frames, t, nearest, breaks) if nearest else interpolate_grids(v, frames, t)

    out = gray
    if field is not None:
        out = apply_sensor_field(out, torch.as_tensor(field, device=gray.device), float(at(np.asarray(drift))))
    if grids is not None:
        out = apply_appearance(out, torch.as_tensor(np.asarray(at(grids), np.float32), device=gray.device))
    return out
