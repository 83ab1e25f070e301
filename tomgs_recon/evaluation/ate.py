"""Absolute trajectory error (ATE) after alignment, as evo's ``ape`` computes it.

evo reference: ``evo_ape tum ref est -as`` = APE of the translation part after Sim(3) Umeyama
alignment of the estimate onto the reference (``align=True, correct_scale=True``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tomgs_recon.geometry.align import umeyama


@dataclass
class ATEResult:
    rmse: float
    mean: float
    median: float
    std: float
    max: float
    n: int
    scale: float
    path_length: float
    """length of the reference path (scene units)"""
    errors: np.ndarray
    """per-pose translation error after alignment (N,)"""
    aligned_positions: np.ndarray
    """estimate positions after alignment (N, 3)"""

    @property
    def rmse_percent_of_path(self) -> float:
        return 100.0 * self.rmse / self.path_length if self.path_length > 0 else float("nan")

    def figures(self) -> dict:
        return {"ate_rmse": self.rmse, "ate_mean": self.mean, "ate_median": self.median,
                "ate_max": self.max, "ate_n": self.n, "ate_scale": self.scale,
                "path_length": self.path_length, "ate_rmse_percent_path": self.rmse_percent_of_path}


def path_length(positions: np.ndarray) -> float:
    p = np.asarray(positions, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def ate(est_positions: np.ndarray, ref_positions: np.ndarray, align: str = "sim3") -> ATEResult:
    """ATE of ``est_positions`` (N,3) against ``ref_positions`` (N,3), already associated.

    ``align``: ``"sim3"`` (Umeyama with scale; the monocular protocol), ``"se3"`` or ``"none"``.
    """
    est = np.asarray(est_positions, dtype=np.float64)
    ref = np.asarray(ref_positions, dtype=np.float64)
    if est.shape != ref.shape:
        raise ValueError(f"ATE needs equal shapes, got {est.shape} and {ref.shape}")
    if align == "none":
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    elif align in ("sim3", "se3"):
        s, R, t = umeyama(est, ref, with_scale=(align == "sim3"))
    else:
        raise ValueError(f"unknown alignment {align!r} (sim3|se3|none)")
    aligned = s * est @ R.T + t
    err = np.linalg.norm(aligned - ref, axis=1)
    return ATEResult(
        rmse=float(np.sqrt(np.mean(err ** 2))), mean=float(err.mean()), median=float(np.median(err)),
        std=float(err.std()), max=float(err.max()), n=int(len(err)), scale=float(s),
        path_length=path_length(ref), errors=err, aligned_positions=aligned,
    )
