"""COLMAP sparse models (``cameras``, ``images``, ``points3D``; binary or text) through pycolmap.

Written models hold one PINHOLE camera, one image per pose (world-to-camera ``T_cw``, image ids
1..N in the given order) and points3D with colours and empty tracks. pycolmap 4.x also writes
``rigs`` and ``frames`` files; the three classic files keep graphdeco's binary layout, so 3DGS
trainers read them (docs/splatting.md §8).

Pixel convention: our intrinsics put pixel centres at integer coordinates (OpenCV); COLMAP puts
them at +0.5. The writer stores cx + 0.5, cy + 0.5 and the reader subtracts 0.5 again.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tomgs_formats.workspace import atomic_dir
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera

COLMAP_PIXEL_SHIFT = 0.5


@dataclass
class ColmapModel:
    camera: PinholeCamera
    """OpenCV pixel-centre convention (0.5 already subtracted)"""
    names: list[str]
    """image names in image_id order"""
    T_cw: np.ndarray
    """(N, 4, 4) world-to-camera"""
    points_xyz: np.ndarray
    """(M, 3) float64"""
    points_rgb: np.ndarray
    """(M, 3) uint8"""


def colors_to_rgb8(colors, n: int) -> np.ndarray:
    """(n, 3) uint8 from gray (n,) or rgb (n, 3); integer input is 0..255, float input is 0..1."""
    if colors is None:
        return np.full((n, 3), 128, np.uint8)
    c = np.asarray(colors)
    if c.ndim == 1 or (c.ndim == 2 and c.shape[1] == 1):
        c = np.repeat(c.reshape(-1, 1), 3, axis=1)
    if c.shape != (n, 3):
        raise ValueError(f"point colours must be (N,) gray or (N, 3) rgb for N={n}, got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        c = np.round(np.clip(c, 0.0, 1.0) * 255.0)
    return np.clip(c, 0, 255).astype(np.uint8)


def _pycolmap():
    import pycolmap  # heavy import, kept local

    return pycolmap


def build_reconstruction(camera: PinholeCamera, names, T_cw, points_xyz=None, points_colors=None):
    """A ``pycolmap.Reconstruction`` holding the camera, the posed images and the points."""
    pycolmap = _pycolmap()
    T = np.asarray(T_cw, dtype=np.float64).reshape(-1, 4, 4)
    names = [str(n) for n in names]
    if len(names) != len(T):
        raise ValueError(f"{len(names)} image names for {len(T)} poses")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        camera_id=1, model="PINHOLE", width=int(camera.width), height=int(camera.height),
        params=[camera.fx, camera.fy, camera.cx + COLMAP_PIXEL_SHIFT, camera.cy + COLMAP_PIXEL_SHIFT],
    )
    rec.add_camera_with_trivial_rig(cam)
    for i, (name, Ti) in enumerate(zip(names, T), start=1):
        img = pycolmap.Image(name=name, keypoints=np.zeros((0, 2)), camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(Ti[:3, :4])))
    if points_xyz is not None:
        xyz = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        rgb = colors_to_rgb8(points_colors, len(xyz))
        for p, c in zip(xyz, rgb):  # pycolmap has no bulk insert (write_colmap_model avoids this path)
            rec.add_point3D(p, pycolmap.Track(), c)
    return rec


_P3D_DTYPE = np.dtype([("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"),
                       ("track_len", "<u8")])  # 51-byte record with an empty track (docs/splatting.md §8)


def write_points3d(dir: str | Path, xyz, rgb8, text: bool = False) -> None:
    """``points3D.bin`` / ``.txt`` with empty tracks, vectorised (ids 1..M, error -1 as COLMAP writes)."""
    d = Path(dir)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb8 = np.asarray(rgb8, dtype=np.uint8).reshape(-1, 3)
    ids = np.arange(1, len(xyz) + 1, dtype=np.uint64)
    if text:
        header = ("# 3D point list with one line of data per point:\n"
                  "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                  f"# Number of points: {len(xyz)}, mean track length: 0\n")
        body = "".join(f"{i} {x!r} {y!r} {z!r} {r} {g} {b} -1\n"
                       for i, (x, y, z), (r, g, b) in zip(ids.tolist(), xyz.tolist(), rgb8.tolist()))
        (d / "points3D.txt").write_text(header + body)
        return
    rec = np.zeros(len(xyz), dtype=_P3D_DTYPE)
    rec["id"], rec["xyz"], rec["rgb"], rec["error"] = ids, xyz, rgb8, -1.0
    with open(d / "points3D.bin", "wb") as f:
        f.write(np.uint64(len(xyz)).tobytes())
        f.write(rec.tobytes())


def read_points3d(dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (M,3) float64, rgb (M,3) uint8) from ``points3D.bin`` or ``.txt`` (tracks skipped), id order."""
    d = Path(dir)
    if (d / "points3D.bin").exists():
        b = (d / "points3D.bin").read_bytes()
        n = int(np.frombuffer(b[:8], "<u8")[0]) if len(b) >= 8 else 0
        if len(b) == 8 + n * _P3D_DTYPE.itemsize:  # every track empty: one vectorised read
            rec = np.frombuffer(b, dtype=_P3D_DTYPE, count=n, offset=8)
        else:  # variable-length tracks: walk the records, reading only the fixed part
            rec = np.zeros(n, dtype=_P3D_DTYPE)
            off, fixed = 8, _P3D_DTYPE.itemsize
            for k in range(n):
                rec[k] = np.frombuffer(b, dtype=_P3D_DTYPE, count=1, offset=off)[0]
                off += fixed + 8 * int(rec["track_len"][k])
            if off != len(b):
                raise InputError(f"{d / 'points3D.bin'}: truncated or malformed")
        order = np.argsort(rec["id"], kind="stable")
        return rec["xyz"][order].astype(np.float64), rec["rgb"][order].astype(np.uint8)
    if (d / "points3D.txt").exists():
        rows = [ln.split()[:7] for ln in (d / "points3D.txt").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
        if not rows:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        a = np.array(rows, dtype=np.float64)
        order = np.argsort(a[:, 0], kind="stable")
        return a[order, 1:4], a[order, 4:7].astype(np.uint8)
    return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)


def write_colmap_model(dir: str | Path, camera: PinholeCamera, names, T_cw, points_xyz=None,
                       points_gray_or_rgb=None, text: bool = False) -> None:
    """Write a COLMAP model into ``dir`` (replaced atomically); binary unless ``text``.

    Cameras, images, rigs and frames are written by pycolmap; points3D (empty tracks) by
    :func:`write_points3d` in one vectorised write, in the same classic layout.
    """
    rec = build_reconstruction(camera, names, T_cw)
    xyz = np.zeros((0, 3)) if points_xyz is None else np.asarray(points_xyz, np.float64).reshape(-1, 3)
    rgb = colors_to_rgb8(points_gray_or_rgb, len(xyz))
    with atomic_dir(dir) as tmp:
        if text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
        write_points3d(tmp, xyz, rgb, text=text)


def read_colmap_model(dir: str | Path) -> ColmapModel:
    """Read a binary or text COLMAP model (first camera must be PINHOLE or SIMPLE_PINHOLE)."""
    pycolmap = _pycolmap()
    d = Path(dir)
    has_bin = (d / "cameras.bin").exists()
    has_txt = (d / "cameras.txt").exists()
    if not (has_bin or has_txt):
        raise InputError(f"{d}: no COLMAP model (cameras.bin / cameras.txt missing)")
    rec = pycolmap.Reconstruction()
    try:
        if has_bin:
            rec.read_binary(str(d))
        else:
            rec.read_text(str(d))
    except Exception as e:
        raise InputError(f"{d}: unreadable COLMAP model ({e})") from e
    if len(rec.cameras) == 0:
        raise InputError(f"{d}: COLMAP model has no camera")
    cam = rec.cameras[sorted(rec.cameras.keys())[0]]
    model = str(cam.model_name) if hasattr(cam, "model_name") else str(cam.model)
    p = np.asarray(cam.params, dtype=np.float64)
    if model.endswith("SIMPLE_PINHOLE"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model.endswith("PINHOLE"):
        fx, fy, cx, cy = p[:4]
    else:
        raise InputError(f"{d}: camera model {model} is not PINHOLE")
    camera = PinholeCamera(float(fx), float(fy), float(cx) - COLMAP_PIXEL_SHIFT,
                           float(cy) - COLMAP_PIXEL_SHIFT, int(cam.width), int(cam.height))
    ids = sorted(rec.images.keys())
    names, T = [], np.zeros((len(ids), 4, 4))
    for k, iid in enumerate(ids):
        im = rec.images[iid]
        names.append(im.name)
        T[k, :3, :4] = im.cam_from_world().matrix()
        T[k, 3, 3] = 1.0
    xyz, rgb = read_points3d(d)
    return ColmapModel(camera, names, T, xyz, rgb)
