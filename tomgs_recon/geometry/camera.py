"""Pinhole camera model and the project's geometric conventions (stated once, here).

Conventions
-----------
* **Poses.** ``T_cw`` is world-to-camera (x_c = R_cw x_w + t_cw), as COLMAP and DROID store it;
  ``T_wc = T_cw^-1`` is camera-to-world, as TUM trajectories store it. In memory poses are 4x4
  matrices (numpy or torch). Camera axes: x right, y down, z forward (OpenCV).
* **Quaternions** are (w, x, y, z) everywhere in memory and in COLMAP/PLY files; only the TUM text
  format uses its own (qx, qy, qz, qw) order, converted at the file boundary.
* **Depth.** ``depth`` / ``depth_m`` is z-depth along the optical axis (not ray length), in scene
  units (metres when the scale is metric, arbitrary but consistent for monocular tracking).
  ``disp`` is inverse depth 1/z. Invalid depth is 0 (and invalid disparity 0).
* **Pixels.** Integer pixel (u, v) = (column, row) has its *centre* at image coordinate (u, v)
  (OpenCV convention); the image spans [-0.5, W-0.5] x [-0.5, H-0.5]. COLMAP places pixel centres
  at +0.5, so the COLMAP writer/reader adds/subtracts 0.5 to/from cx, cy.
* **Resizing** by factor s maps coordinate x to (x + 0.5)*s - 0.5, hence cx' = (cx + 0.5)*s - 0.5
  and fx' = fx*s. The 1/8 tracking grid samples pixel centres of 8x8 blocks: its intrinsics
  follow the same rule with s = 1/8.
* **Units**: timestamps in seconds, angles in radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point (px, OpenCV pixel centres) at an image size: the part a
    :class:`PinholeCamera` and a lens calibration with distortion (``tomgs_formats.calibration``)
    share."""

    fx: float
    """focal length along x (px)"""
    fy: float
    """focal length along y (px)"""
    cx: float
    """principal point x (px, OpenCV pixel centres)"""
    cy: float
    """principal point y (px)"""
    width: int
    """image width (px)"""
    height: int
    """image height (px)"""

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PinholeCamera(Intrinsics):
    """Undistorted pinhole intrinsics at a given resolution (OpenCV pixel-centre convention)."""

    PIXEL_CONVENTION = "opencv: pixel (u,v) centre at (u,v); COLMAP files add 0.5 to cx,cy"

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    def scaled(self, sx: float, sy: float | None = None, width: int | None = None,
               height: int | None = None) -> "PinholeCamera":
        """Intrinsics after resizing the image by (sx, sy) (see module docstring)."""
        sy = sx if sy is None else sy
        w = int(round(self.width * sx)) if width is None else int(width)
        h = int(round(self.height * sy)) if height is None else int(height)
        return PinholeCamera(
            fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
            width=w, height=h,
        )

    def resized(self, width: int, height: int) -> "PinholeCamera":
        """Intrinsics of the same view resized to ``width`` x ``height``."""
        return self.scaled(width / self.width, height / self.height, width=width, height=height)

    def to_dict(self) -> dict:
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "width": int(self.width), "height": int(self.height)}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   int(d["width"]), int(d["height"]))

    # --- projection (numpy; torch versions live with the algorithms that need gradients) -----
    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) float arrays of shape (H, W) holding every pixel centre."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return u, v

    def unproject(self, depth: np.ndarray) -> np.ndarray:
        """Camera-frame points (H, W, 3) of a z-depth map (H, W)."""
        u, v = self.pixel_grid()
        x = (u - self.cx) / self.fx * depth
        y = (v - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=-1)

    def project(self, pts_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (..., 2) and z-depth (...) of camera-frame points (..., 3)."""
        z = pts_c[..., 2]
        zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
        u = self.fx * pts_c[..., 0] / zs + self.cx
        v = self.fy * pts_c[..., 1] / zs + self.cy
        return np.stack([u, v], axis=-1), z


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid (or similarity) transform to points (..., 3)."""
    return pts @ T[:3, :3].T + T[:3, 3]


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (works on stacks (..., 4, 4))."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    Ti[..., 3, 3] = 1.0
    return Ti


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (w, x, y, z) order (normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) in (w, x, y, z) order with w >= 0 from rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    for k in range(m.shape[0]):  # small N (poses); branchy Shepperd method
        a = m[k]
        if tr[k] > 0:
            s = np.sqrt(tr[k] + 1.0) * 2
            out[k] = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2]) * 2
            out[k] = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif a[1, 1] > a[2, 2]:
            s = np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2]) * 2
            out[k] = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1]) * 2
            out[k] = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1
    return out.reshape(R.shape[:-2] + (4,))
