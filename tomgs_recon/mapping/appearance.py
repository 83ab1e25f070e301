"""Per-keyframe appearance fields: a smooth gain and bias that absorb each frame's own tone mapping.

Why: an 8-bit thermal frame is a *local*, per-frame tone mapping of the radiometric image
(Fieldscale's min/max fields over an 8x8 grid, its EMA, gamma and CLAHE; AGC in general). The same
surface gets a different gray level in different frames, depending on what else is in the patch.
A static map trained on such frames averages these changes and renders each view with smooth
blotches of error. On the 240-frame bench, removing the smooth part of the held-out error
(Gaussian sigma 16 px) raised PSNR from 25.9 to 28.0 dB (bench/RESULTS.md).

Model (this project's addition; TOM-GS eq. (11) has no appearance term, MonoGS has a per-frame
affine exposure ``exp(a) I + b``): keyframe ``k`` sees the map through

    gray'_k(u) = (1 + a_k(u)) * gray(u) + b_k(u),

with ``a_k``, ``b_k`` bilinear interpolations (OpenCV/torch half-pixel centres) of a coarse grid of
``cell_px``-pixel cells (16 px: a 16x20 grid at 320x256). The grids are optimised with the map and pulled towards identity by
:func:`appearance_penalty`. The mapper centres them (each channel's mean over the keyframes and
cells is zero): a uniform change of all keyframes' gain or bias is exactly a change of the map's
gray. The map itself keeps the canonical appearance (the PLY has no appearance term): a
tone-neutral scene that matches no single frame's tone exactly. Rendered alone it scores lower
against the frames than a map trained without appearance (240-frame bench: 22.4 vs 26 dB), which
fits each frame's local tone as far as a static map can; centring per cell instead of globally
did not change that (22.1 dB), a stronger identity prior does (weight 20: 25.8 dB) at the cost of
the held-out views (27.0 instead of 28.3 dB).

A frame that is not a keyframe (a held-out view) gets the appearance interpolated in time from the
two mapping keyframes around it (:func:`interpolate_grids`): tone mapping changes smoothly
(Fieldscale's EMA), and no pixel of the held-out frame is used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class AppearanceConfig:
    """Per-keyframe appearance fields (see module docstring)."""

    enabled: bool = True
    cell_px: int = 16        # grid cell at full resolution. Fieldscale's fields and CLAHE tiles are
    #   bilinear over H/8 x W/8 patches (32x40 px at 320x256): cells of half that size can follow
    #   them; finer cells would fit image content rather than tone. bench/map.py 240 frames:
    #   32 px 28.29-28.39 dB held-out, 16 px 28.73 dB
    lr: float = 2e-3         # Adam learning rate of the grid values
    weight: float = 1.0      # weight of the identity prior (mean of a^2 + b^2) in the loss.
    #   bench/map.py 240 frames, 32-px cells: 1 -> held-out 28.3 dB, the map alone 22.7 dB;
    #   20 -> 27.0 / 25.8 dB (no appearance: 25.9-26.2 dB)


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


def appearance_penalty(grids: torch.Tensor) -> torch.Tensor:
    """Identity prior: mean of the squared grid values (gain-1 and bias) of the given grids."""
    return (grids ** 2).mean()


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
