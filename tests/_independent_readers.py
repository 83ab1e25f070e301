"""Independent readers used by several tests (written from the published layouts, not from
the project's own writers): the classic COLMAP binary model (graphdeco's colmap_loader layout,
docs/splatting.md §8) and a 3DGS PLY header check with the rules SuperSplat's parser applies
(playcanvas ply.js: binary only, known type names only, no unknown header keywords), and a
loader with graphdeco 3DGS's property rules."""
from __future__ import annotations

import struct

def parse_cameras_bin(path):
    b = path.read_bytes()
    (n,) = struct.unpack_from("<Q", b, 0)
    off, cams = 8, {}
    for _ in range(n):
        cid, model, w, h = struct.unpack_from("<iiQQ", b, off)
        off += 24
        assert model == 1  # PINHOLE
        params = struct.unpack_from("<4d", b, off)
        off += 32
        cams[cid] = (w, h, params)
    assert off == len(b)
    return cams


def parse_images_bin(path):
    b = path.read_bytes()
    (n,) = struct.unpack_from("<Q", b, 0)
    off, imgs = 8, {}
    for _ in range(n):
        iid = struct.unpack_from("<i", b, off)[0]
        q = struct.unpack_from("<4d", b, off + 4)
        t = struct.unpack_from("<3d", b, off + 36)
        cid = struct.unpack_from("<i", b, off + 60)[0]
        off += 64
        end = b.index(b"\x00", off)
        name = b[off:end].decode()
        off = end + 1
        (npts,) = struct.unpack_from("<Q", b, off)
        off += 8 + npts * 24
        imgs[iid] = (q, t, cid, name)
    assert off == len(b)
    return imgs


def parse_points_bin(path):
    b = path.read_bytes()
    (n,) = struct.unpack_from("<Q", b, 0)
    off, pts = 8, {}
    for _ in range(n):
        pid = struct.unpack_from("<Q", b, off)[0]
        xyz = struct.unpack_from("<3d", b, off + 8)
        rgb = struct.unpack_from("<3B", b, off + 32)
        (tl,) = struct.unpack_from("<Q", b, off + 43)
        off += 51 + tl * 8
        pts[pid] = (xyz, rgb)
    assert off == len(b)
    return pts




SUPERSPLAT_TYPES = {"char", "uchar", "short", "ushort", "int", "uint", "float", "double"}
SUPERSPLAT_KEYWORDS = {"ply", "format", "element", "property", "comment", "end_header"}
SPLAT_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def check_supersplat_header(path) -> dict:
    """Validate a splat PLY header as SuperSplat does; returns {"n": count, "props": [...]}."""
    b = open(path, "rb").read(65536)
    end = b.index(b"end_header\n") + len(b"end_header\n")
    lines = b[:end].decode("ascii").strip().split("\n")
    assert lines[0] == "ply", lines[0]
    assert lines[1] == "format binary_little_endian 1.0", lines[1]
    props, n, elements = [], None, []
    for ln in lines[2:]:
        kw = ln.split()[0]
        assert kw in SUPERSPLAT_KEYWORDS, f"unknown header keyword {kw!r}"
        if kw == "element":
            elements.append(ln.split()[1])
            if ln.split()[1] == "vertex":
                n = int(ln.split()[2])
        elif kw == "property":
            parts = ln.split()
            assert parts[1] in SUPERSPLAT_TYPES, f"type {parts[1]!r} not accepted by SuperSplat"
            props.append(parts[2])
    assert elements == ["vertex"], elements
    for k in SPLAT_REQUIRED:
        assert k in props, f"missing property {k}"
    rest = [p for p in props if p.startswith("f_rest_")]
    assert len(rest) in (0, 9, 24, 45), len(rest)
    size = {"float": 4, "double": 8}
    return {"n": n, "props": props, "header_bytes": end}


def graphdeco_style_load(path, max_sh_degree: int) -> dict:
    """Load a splat PLY by the rules graphdeco's 3DGS ``load_ply`` applies (docs/splatting.md §4):
    positions, opacity and DC by exact name; ``f_rest_*``, ``scale_*`` and ``rot*`` collected by
    name prefix (sorted by their index), the ``f_rest_*`` count asserted to be
    3 * ((max_sh_degree + 1)^2 - 1); every other property is never looked at."""
    import numpy as np
    from plyfile import PlyData

    el = PlyData.read(str(path)).elements[0]
    names = [p.name for p in el.properties]
    key = lambda s: int(s.split("_")[-1])  # noqa: E731
    rest = sorted([n for n in names if n.startswith("f_rest_")], key=key)
    assert len(rest) == 3 * (max_sh_degree + 1) ** 2 - 3, (len(rest), max_sh_degree)
    scales = sorted([n for n in names if n.startswith("scale_")], key=key)
    rots = sorted([n for n in names if n.startswith("rot")], key=key)
    assert len(scales) == 3 and len(rots) == 4, (scales, rots)
    col = lambda n: np.asarray(el[n], dtype=np.float32)  # noqa: E731
    return {"xyz": np.stack([col("x"), col("y"), col("z")], 1), "opacity": col("opacity"),
            "f_dc": np.stack([col(f"f_dc_{i}") for i in range(3)], 1),
            "f_rest": np.stack([col(n) for n in rest], 1) if rest else np.zeros((el.count, 0), np.float32),
            "scale": np.stack([col(n) for n in scales], 1), "rot": np.stack([col(n) for n in rots], 1)}
