"""Triangle-mesh PLY (binary little-endian, via plyfile): vertex x y z [red green blue]
[extra float properties, e.g. ``counts`` and ``kelvin``], face vertex_indices — readable by open3d,
MeshLab, Blender, CloudCompare (which list the extras as scalar fields)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from tomgs_formats.workspace import atomic_file


_STANDARD = ("x", "y", "z", "red", "green", "blue", "nx", "ny", "nz", "alpha")


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
                   colors: np.ndarray | None = None, extra: dict[str, np.ndarray] | None = None) -> None:
    """Write a mesh atomically; ``extra`` name -> (V,) finite floats as per-vertex properties."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    extra = {k: np.asarray(a, np.float64).reshape(-1) for k, a in (extra or {}).items()}
    for k, a in extra.items():
        if not k.isidentifier() or k in _STANDARD:
            raise ValueError(f"extra mesh property {k!r}: must be a plain name that is not a standard one")
        if len(a) != len(v) or not np.isfinite(a).all():
            raise ValueError(f"{path}: extra property {k!r} needs {len(v)} finite values; not written")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [(k, "<f4") for k in extra]
    vert = np.zeros(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v.T
    if colors is not None:
        c = np.clip(np.asarray(colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = c[:, 0], c[:, 1], c[:, 2]
    for k, a in extra.items():
        vert[k] = a
    face = np.zeros(len(f), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = f
    with atomic_file(path) as tmp:
        PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")],
                byte_order="<").write(str(tmp))


def read_mesh_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    verts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    faces = np.stack(ply["face"]["vertex_indices"]).astype(np.int64) if len(ply["face"].data) else np.zeros((0, 3), np.int64)
    return verts, faces
