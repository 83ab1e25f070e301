"""3D Gaussian Splatting PLY (graphdeco property names), grayscale or colour-mapped maps.

One ``vertex`` element, binary little-endian, every property ``float`` (not ``float32``, which
antimatter15's viewer misreads). Two layouts (docs/splatting.md §4):

* ``layout="dc"`` (default, SH degree 0): ``x y z f_dc_0..2 opacity scale_0..2 rot_0..3``. The map
  has no view-dependent terms, so zero normals and 45 zero ``f_rest_*`` would be ~70 % of the file.
  SuperSplat, Spark and antimatter15 read it; graphdeco's loader reads it only with
  ``sh_degree 0`` (it asserts the ``f_rest_*`` count against its maximum SH degree).
* ``layout="full"``: the 62-float graphdeco layout ``x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity
  scale_0..2 rot_0..3`` (normals and ``f_rest`` zero) for loaders fixed at SH degree 3.

``opacity`` is the logit, ``scale_*`` the log scale, ``rot_*`` the quaternion (w, x, y, z). Gray g in
[0, 1] is stored in all three DC channels as (g - 0.5) / C0 with C0 = 0.28209479177387814; with
``rgb`` (a colour map of the gray, [N, 3] in [0, 1]) each channel gets its own colour.

``extra`` adds per-vertex float properties after the standard ones (e.g. ``counts``, the
radiometric value, and ``kelvin``). Their names never begin with a prefix graphdeco-style loaders
collect (``f_dc_``, ``f_rest_``, ``scale_``, ``rot``) nor repeat a standard name, so those loaders
ignore them; ``comments`` become PLY ``comment`` lines (allowed by SuperSplat's header rules).
Non-finite values are refused, never written (viewers break on NaN/inf).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError

SH_C0 = 0.28209479177387814
N_REST = 45  # SH degree 3: 3 * ((3 + 1)^2 - 1)
LAYOUTS = ("dc", "full")
_RESERVED_PREFIXES = ("f_dc_", "f_rest_", "scale_", "rot")  # what graphdeco-style loaders collect


def splat_property_names(layout: str = "dc") -> list[str]:
    """Standard property names in file order for ``layout`` ("dc": SH degree 0, "full": 62 floats)."""
    if layout not in LAYOUTS:
        raise ValueError(f"PLY layout {layout!r}: choose dc or full")
    full = layout == "full"
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if full else []) + [f"f_dc_{i}" for i in range(3)]
    if full:
        names += [f"f_rest_{i}" for i in range(N_REST)]
    return names + ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]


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


def _check_extra_name(name: str, standard: list[str]) -> None:
    if not name.isidentifier() or name in standard or name in splat_property_names("full") \
            or name.startswith(_RESERVED_PREFIXES):
        raise ValueError(f"extra PLY property {name!r}: must be a plain name that graphdeco-style "
                         f"loaders ignore (no f_dc_/f_rest_/scale_/rot prefix, not a standard name)")


def write_splat_ply(path: str | Path, means, quats_wxyz, log_scales, opacity_logits, gray,
                    layout: str = "dc", rgb=None, extra: dict | None = None,
                    comments: list[str] | None = None) -> None:
    """Write N Gaussians as a 3DGS PLY (atomically). Arrays: (N,3) (N,4) (N,3) (N,) (N,);
    ``rgb`` (N,3) in [0, 1] replaces the gray in the DC channels; ``extra`` name -> (N,) floats."""
    path = Path(path)
    means = _np(means).reshape(-1, 3)
    n = len(means)
    names = splat_property_names(layout)
    extra = {k: _np(v).reshape(n) for k, v in (extra or {}).items()}
    for k in extra:
        _check_extra_name(k, names)
    cols = {"position": means, "rotation": _np(quats_wxyz).reshape(n, 4),
            "scale": _np(log_scales).reshape(n, 3), "opacity": _np(opacity_logits).reshape(n),
            "colour": _np(gray).reshape(n) if rgb is None else _np(rgb).reshape(n, 3)}
    cols.update({f"property {k}": v for k, v in extra.items()})
    for label, arr in cols.items():
        bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
        if bad.any():  # viewers break on NaN/inf: never emit one
            raise ValueError(f"{path}: {int(bad.sum())} Gaussian(s) with a non-finite {label} "
                             f"(first: index {int(np.flatnonzero(bad)[0])}); not written")
    data = np.zeros(n, dtype=[(k, "<f4") for k in names + list(extra)])
    data["x"], data["y"], data["z"] = means.T
    dc = gray_to_dc(cols["colour"])
    for i in range(3):
        data[f"f_dc_{i}"] = dc if rgb is None else dc[:, i]
        data[f"scale_{i}"] = cols["scale"][:, i]
    data["opacity"] = cols["opacity"]
    for i in range(4):
        data[f"rot_{i}"] = cols["rotation"][:, i]
    for k, v in extra.items():
        data[k] = v
    el = PlyElement.describe(data, "vertex")
    with atomic_file(path) as tmp:
        PlyData([el], text=False, byte_order="<", comments=list(comments or [])).write(str(tmp))


def read_splat_ply(path: str | Path) -> dict:
    """Read a 3DGS PLY (either layout) -> dict(means, quats, log_scales, opacity_logits, gray,
    extra, comments, layout).

    Gray is the mean of the three DC channels mapped back through 0.5 + C0 * f_dc. Quaternions are
    returned as stored (w, x, y, z), not normalised. ``extra`` holds every non-standard vertex
    property (name -> float32 array), ``comments`` the header comments.
    """
    path = Path(path)
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as e:  # plyfile raises several types on malformed input
        raise InputError(f"{path}: not a readable PLY ({type(e).__name__}: {e})") from e
    need = splat_property_names("dc")
    missing = [k for k in need if k not in v.dtype.names]
    if missing:
        raise InputError(f"{path}: not a 3DGS PLY (missing properties {', '.join(missing)})")
    col = lambda k: np.asarray(v[k], dtype=np.float32)  # noqa: E731
    dc = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=1)
    standard = set(splat_property_names("full"))
    return {
        "means": np.stack([col("x"), col("y"), col("z")], axis=1),
        "quats": np.stack([col(f"rot_{i}") for i in range(4)], axis=1),
        "log_scales": np.stack([col(f"scale_{i}") for i in range(3)], axis=1),
        "opacity_logits": col("opacity"),
        "gray": dc_to_gray(dc.mean(axis=1)).astype(np.float32),
        "extra": {k: col(k) for k in v.dtype.names if k not in standard},
        "comments": list(ply.comments),
        "layout": "full" if "f_rest_0" in v.dtype.names else "dc",
    }
