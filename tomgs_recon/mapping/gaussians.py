"""The Gaussian map: parameters as tensors, spawning from proxy depth, PLY array conversion.

Parameterisation (what the optimiser sees):

* ``means`` [N,3] world positions;
* ``quats`` [N,4] rotation quaternions (w, x, y, z), normalised before rendering;
* ``log_scales`` [N,3] log standard deviations (``exp`` before rendering), as the 3DGS PLY stores;
* ``opacity_logits`` [N] (``sigmoid`` before rendering), as the 3DGS PLY stores;
* ``gray`` [N] **raw linear gray in [0, 1]** (not a logit): a sigmoid would stall gradients on
  saturated thermal pixels; the mapper projects it back into [0, 1] after every optimiser step,
  so it is exactly the ``g`` the PLY writer expects (f_dc = (g − 0.5)/C0).

Bookkeeping (not optimised): ``kf_id`` [N] int64 — index (into the mapper's keyframe list) of the
keyframe that spawned each Gaussian, used by the observation-count prune (MonoGS).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "gray")


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


@dataclass
class GaussianModel:
    """A set of 3-D Gaussians (see module docstring for the parameterisation)."""

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    gray: torch.Tensor
    kf_id: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.int64))

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        if self.kf_id.numel() != n:
            self.kf_id = torch.full((n,), -1, dtype=torch.int64)
        for name in PARAM_NAMES:
            t = getattr(self, name)
            if t.shape[0] != n:
                raise ValueError(f"GaussianModel.{name} has {t.shape[0]} rows, means has {n}")

    # --- construction -------------------------------------------------------------------
    @classmethod
    def empty(cls) -> "GaussianModel":
        z = torch.zeros
        return cls(z(0, 3), z(0, 4), z(0, 3), z(0), z(0), torch.zeros(0, dtype=torch.int64))

    @classmethod
    def from_points(cls, xyz: np.ndarray, gray: np.ndarray, scale: np.ndarray, opacity: float = 0.5,
                    kf_id: int = -1) -> "GaussianModel":
        """Isotropic Gaussians at ``xyz`` [M,3] with std ``scale`` [M], identity rotation."""
        m = xyz.shape[0]
        q = torch.zeros(m, 4)
        q[:, 0] = 1.0
        ls = torch.log(torch.as_tensor(np.maximum(scale, 1e-7), dtype=torch.float32))[:, None].repeat(1, 3)
        return cls(
            means=torch.as_tensor(xyz, dtype=torch.float32),
            quats=q,
            log_scales=ls,
            opacity_logits=torch.full((m,), _logit(opacity)),
            gray=torch.as_tensor(np.clip(gray, 0.0, 1.0), dtype=torch.float32),
            kf_id=torch.full((m,), int(kf_id), dtype=torch.int64),
        )

    # --- activated views ----------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def unit_quats(self) -> torch.Tensor:
        return torch.nn.functional.normalize(self.quats, dim=-1)

    def params(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in PARAM_NAMES}

    def set_params(self, params: dict[str, torch.Tensor], kf_id: torch.Tensor) -> None:
        for k in PARAM_NAMES:
            setattr(self, k, params[k])
        self.kf_id = kf_id

    def to(self, device) -> "GaussianModel":
        """Copy with the parameters on ``device`` (``kf_id`` stays on the CPU)."""
        return GaussianModel(**{k: getattr(self, k).detach().to(device) for k in PARAM_NAMES},
                             kf_id=self.kf_id.clone())

    def detached(self) -> "GaussianModel":
        return GaussianModel(**{k: getattr(self, k).detach().clone() for k in PARAM_NAMES},
                             kf_id=self.kf_id.clone())

    def cat(self, other: "GaussianModel") -> "GaussianModel":
        """Concatenation (detached tensors) of two models."""
        return GaussianModel(**{k: torch.cat([getattr(self, k).detach(), getattr(other, k).detach()])
                                for k in PARAM_NAMES},
                             kf_id=torch.cat([self.kf_id, other.kf_id]))

    # --- serialisation ------------------------------------------------------------------
    def state_dict(self) -> dict:
        d = {k: getattr(self, k).detach().cpu().clone() for k in PARAM_NAMES}
        d["kf_id"] = self.kf_id.cpu().clone()
        return d

    @classmethod
    def from_state_dict(cls, d: dict) -> "GaussianModel":
        return cls(**{k: d[k].float() for k in PARAM_NAMES}, kf_id=d["kf_id"].long())

    def to_ply_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for ``tomgs_formats.splat_ply.write_splat_ply`` (keyword names match).

        ``quats_wxyz`` normalised, ``log_scales`` and ``opacity_logits`` as stored (the PLY stores
        log scales and opacity logits), ``gray`` clipped to [0, 1]. Gaussians with any non-finite
        value are left out (viewers break on NaN/inf, and such a Gaussian renders nothing useful).
        """
        d = {
            "means": self.means.detach().cpu().numpy().astype(np.float32),
            "quats_wxyz": self.unit_quats.detach().cpu().numpy().astype(np.float32),
            "log_scales": self.log_scales.detach().cpu().numpy().astype(np.float32),
            "opacity_logits": self.opacity_logits.detach().cpu().numpy().astype(np.float32),
            "gray": self.gray.detach().clamp(0, 1).cpu().numpy().astype(np.float32),
        }
        ok = np.all([np.isfinite(v.reshape(v.shape[0], -1)).all(axis=1) for v in d.values()], axis=0)
        return d if ok.all() else {k: v[ok] for k, v in d.items()}

    @classmethod
    def from_ply_arrays(cls, d: dict) -> "GaussianModel":
        """Inverse of :meth:`to_ply_arrays`; accepts ``read_splat_ply``'s keys (``quats``)."""
        q = d["quats_wxyz"] if "quats_wxyz" in d else d["quats"]
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        return cls(means=t(d["means"]), quats=t(q), log_scales=t(d["log_scales"]),
                   opacity_logits=t(d["opacity_logits"]).reshape(-1), gray=t(d["gray"]).reshape(-1))


def neighbour_scales(xyz: np.ndarray, k: int = 3, max_scale: float | None = None) -> np.ndarray:
    """Initial isotropic std per point: sqrt(mean squared distance to its ``k`` nearest neighbours).

    As 3DGS/MonoGS initialisation (``distCUDA2``: mean of the 3 nearest squared distances). A KD-tree
    keeps it O(M log M).
    """
    from scipy.spatial import cKDTree

    m = xyz.shape[0]
    if m == 0:
        return np.zeros(0)
    if m == 1:
        return np.full(1, 0.01 if max_scale is None else max_scale)
    kk = min(k, m - 1)
    dist, _ = cKDTree(xyz).query(xyz, k=kk + 1)
    d2 = np.mean(dist[:, 1:] ** 2, axis=1)
    s = np.sqrt(np.maximum(d2, 1e-14))
    if max_scale is not None:
        s = np.minimum(s, max_scale)
    return s


def spawn_from_depth(image: np.ndarray, depth: np.ndarray, valid: np.ndarray, T_wc: np.ndarray,
                     K: np.ndarray, downsample: int, rng: np.random.Generator, kf_id: int = -1,
                     candidate_mask: np.ndarray | None = None, opacity: float = 0.5) -> GaussianModel:
    """Gaussians from a keyframe's proxy depth (MonoGS ``create_pcd_from_image_and_depth``).

    Keeps a random 1/``downsample`` of the valid pixels (restricted to ``candidate_mask`` when given),
    unprojects them with ``K`` and the camera-to-world pose ``T_wc``, sets the initial std from the
    neighbour distances (:func:`neighbour_scales`, capped at 10 pixel footprints), opacity 0.5,
    identity rotation and gray from ``image`` (float in [0, 1]).
    """
    ok = np.asarray(valid, bool) & (depth > 0) & np.isfinite(depth)
    if candidate_mask is not None:
        ok &= candidate_mask
    vv, uu = np.nonzero(ok)
    if vv.size == 0:
        return GaussianModel.empty()
    n_keep = max(1, int(round(vv.size / max(downsample, 1))))
    sel = rng.choice(vv.size, size=min(n_keep, vv.size), replace=False)
    vv, uu = vv[sel], uu[sel]
    z = depth[vv, uu].astype(np.float64)
    x = (uu - K[0, 2]) / K[0, 0] * z
    y = (vv - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    pw = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
    footprint = z / K[0, 0]
    s = neighbour_scales(pw)
    s = np.minimum(s, 10.0 * footprint * np.sqrt(max(downsample, 1)))
    s = np.maximum(s, 0.5 * footprint)
    g = np.asarray(image, np.float64)[vv, uu]
    return GaussianModel.from_points(pw, g, s, opacity=opacity, kf_id=kf_id)


def activated_arrays(d: dict, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Render-ready float32 tensors (``means``, unit ``quats``, ``scales``, ``opacities``, ``gray`` in
    [0, 1]) from PLY-layout arrays (:meth:`GaussianModel.to_ply_arrays` or ``read_splat_ply`` keys).
    The arrays are copied, so read-only inputs (memory-mapped, shared between processes) are fine."""
    t = lambda a: torch.from_numpy(np.array(a, np.float32)).to(device)  # noqa: E731
    q = t(d["quats_wxyz"] if "quats_wxyz" in d else d["quats"])
    return {
        "means": t(d["means"]),
        "quats": q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12),
        "scales": torch.exp(t(d["log_scales"])),
        "opacities": torch.sigmoid(t(d["opacity_logits"]).reshape(-1)),
        "gray": t(d["gray"]).reshape(-1).clamp(0, 1),
    }
