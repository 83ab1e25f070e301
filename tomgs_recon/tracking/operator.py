"""The update-operator interface of the TIO tracker (paper Sec. II-A).

An update operator looks at each factor-graph edge (i, j) and, given where the current poses and
inverse depths reproject the 1/8-grid pixels of keyframe i into keyframe j, returns a corrected
flow target and a per-pixel confidence. Dense bundle adjustment then minimises eq. (2) against
those targets. Two operators implement it:

* ``flow`` (:mod:`tomgs_recon.tracking.flow_operator`): checkpoint-free dense optical flow,
  the default;
* ``droid`` (:mod:`tomgs_recon.tracking.droid_operator`): the DROID-SLAM learned ConvGRU operator, for
  users who have ``droid.pth``.

Grid conventions: the tracking grid has ``h = H // 8`` rows and ``w = W // 8`` columns; grid cell
(x, y) samples the centre of the 8x8 pixel block, with intrinsics ``camera.scaled(1/8)``.
Coordinates are (x, y) in grid pixels, tensors are float32 on the operator's device.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class UpdateOut:
    """Operator output for E edges on an (h, w) grid."""

    target: torch.Tensor
    """[E, h, w, 2] corrected target coordinates of i's pixels in j"""
    weight: torch.Tensor
    """[E, h, w, 2] confidences in [0, 1] (x and y separately)"""
    eta: torch.Tensor | None = None
    """[E, h, w] damping from the operator (DROID GraphAgg) or None"""


class UpdateOperator(ABC):
    """Stateful per-sequence operator. Frames are identified by their *keyframe slot* ids."""

    name: str = "abstract"

    @abstractmethod
    def add_frames(self, ids: list[int], images_u8: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Register frames ``ids`` with their enhanced 8-bit images ``[n, H, W]`` (encode/cache)."""

    @abstractmethod
    def remove_frames(self, ids: list[int]) -> None:
        """Forget frames (and every hidden state of edges touching them)."""

    @abstractmethod
    def step(self, ii: torch.Tensor, jj: torch.Tensor, coords1: torch.Tensor) -> UpdateOut:
        """One update for edges ``ii[e] -> jj[e]`` given current reprojections ``coords1 [E,h,w,2]``."""

    def motion_target(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Grid target coordinates (h, w, 2) and confidences (h, w) of the last motion-filter
        measurement (last keyframe -> the frame just tested), when the operator keeps one: the
        frontend initialises a new keyframe's pose from it. Default: None (no such measurement)."""
        return None

    def reset_edges(self, ii: torch.Tensor, jj: torch.Tensor) -> None:  # pragma: no cover - optional
        """Drop per-edge hidden state (edges removed from the active graph)."""
        return None
