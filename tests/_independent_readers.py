"""Independent readers used by several tests (written from the published layouts, not from
the project's own writers): the classic COLMAP binary model (graphdeco's colmap_loader layout,
docs/splatting.md §8) and a 3DGS PLY header check with the rules SuperSplat's parser applies
(playcanvas ply.js: binary only, known type names only, no unknown header keywords)."""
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
