"""Standard 3D Gaussian Splatting PLY (graphdeco layout), grayscale maps.

One ``vertex`` element, binary little-endian, every property ``float`` (not ``float32``, which
antimatter15's viewer misreads), in the order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_44 opacity scale_0 scale_1 scale_2
    rot_0 rot_1 rot_2 rot_3

``opacity`` is the logit, ``scale_*`` the log scale, ``rot_*`` the quaternion (w, x, y, z); normals
and ``f_rest`` are zero. Gray g in [0, 1] is stored in all three DC channels as (g - 0.5) / C0 with
C0 = 0.28209479177387814 (docs/splatting.md §4). ``compact=True`` writes the DC-only variant
``x y z f_dc_0..2 opacity scale_0..2 rot_0..3`` (17 floats) accepted by SuperSplat / Spark.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError

SH_C0 = 0.28209479177387814
N_REST = 45  # SH degree 3: 3 * ((3 + 1)^2 - 1)


def splat_property_names(compact: bool = False) -> list[str]:
    """Property names in file order (full graphdeco layout, or the compact DC-only one)."""
    names = ["x", "y", "z"]
    if not compact:
        names += ["nx", "ny", "nz"]
    names += [f"f_dc_{i}" for i in range(3)]
    if not compact:
        names += [f"f_rest_{i}" for i in range(N_REST)]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    return names


def gray_to_dc(gray: np.ndarray) -> np.ndarray:
    """SH DC coefficient of gray g: f_dc = (g - 0.5) / C0 (inverse of the viewer's 0.5 + C0 * f_dc)."""
    return (np.asarray(gray, dtype=np.float64) - 0.5) / SH_C0


def dc_to_gray(dc: np.ndarray) -> np.ndarray:
    """Gray value of a DC coefficient: g = 0.5 + C0 * f_dc."""
    return 0.5 + SH_C0 * np.asarray(dc, dtype=np.float64)


def _np(a) -> np.ndarray:
    """float64 numpy view of an array or a (possibly grad-tracking, GPU) torch tensor."""
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def write_splat_ply(path: str | Path, means, quats_wxyz, log_scales, opacity_logits, gray,
                    compact: bool = False) -> None:
    """Write N Gaussians as a standard 3DGS PLY (atomically). Arrays: (N,3) (N,4) (N,3) (N,) (N,)."""
    path = Path(path)
    means = _np(means).reshape(-1, 3)
    n = len(means)
    quats = _np(quats_wxyz).reshape(n, 4)
    log_scales = _np(log_scales).reshape(n, 3)
    opac = _np(opacity_logits).reshape(n)
    gray = _np(gray).reshape(n)
    for label, arr in (("position", means), ("rotation", quats), ("scale", log_scales), ("opacity", opac),
                       ("colour", gray)):
        bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
        if bad.any():  # viewers break on NaN/inf: never emit one
            raise ValueError(f"{path}: {int(bad.sum())} Gaussian(s) with a non-finite {label} "
                             f"(first: index {int(np.flatnonzero(bad)[0])}); not written")
    names = splat_property_names(compact)
    data = np.zeros(n, dtype=[(k, "<f4") for k in names])
    data["x"], data["y"], data["z"] = means.T
    dc = gray_to_dc(gray)
    for i in range(3):
        data[f"f_dc_{i}"] = dc
        data[f"scale_{i}"] = log_scales[:, i]
    data["opacity"] = opac
    for i in range(4):
        data[f"rot_{i}"] = quats[:, i]
    el = PlyElement.describe(data, "vertex")
    with atomic_file(path) as tmp:
        PlyData([el], text=False, byte_order="<").write(str(tmp))


def read_splat_ply(path: str | Path) -> dict:
    """Read a 3DGS PLY (full or compact) -> dict(means, quats, log_scales, opacity_logits, gray).

    Gray is the mean of the three DC channels mapped back through 0.5 + C0 * f_dc. Quaternions are
    returned as stored (w, x, y, z), not normalised.
    """
    path = Path(path)
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as e:  # plyfile raises several types on malformed input
        raise InputError(f"{path}: not a readable PLY ({type(e).__name__}: {e})") from e
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + \
        [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    missing = [k for k in need if k not in v.dtype.names]
    if missing:
        raise InputError(f"{path}: not a 3DGS PLY (missing properties {', '.join(missing)})")
    col = lambda k: np.asarray(v[k], dtype=np.float32)  # noqa: E731
    dc = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=1)
    return {
        "means": np.stack([col("x"), col("y"), col("z")], axis=1),
        "quats": np.stack([col(f"rot_{i}") for i in range(4)], axis=1),
        "log_scales": np.stack([col(f"scale_{i}") for i in range(3)], axis=1),
        "opacity_logits": col("opacity"),
        "gray": dc_to_gray(dc.mean(axis=1)).astype(np.float32),
    }
