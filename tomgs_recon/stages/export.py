"""``tomgs export``: hand the reconstruction to other tools.

* ``colmap OUT``: a dataset folder graphdeco's and gsplat's trainers load as is —
  ``OUT/images/<name>.png`` 3-channel 8-bit (their loaders break on 1-channel images) and
  ``OUT/sparse/0/`` (PINHOLE camera, one image per posed non-frozen frame, points3D from the map's
  Gaussians when a map exists, else from the tracker's sparse model).
* ``ply OUT.ply``: the map's 3DGS PLY, SH degree 0 by default (``layout="full"``: the 62-float
  graphdeco layout for loaders fixed at SH degree 3), its colour from one sequence-wide tone map of
  the map's value (``colormap`` gray, inferno, ironbow, ...), the radiometric extra properties
  (``counts``, ``kelvin``) and header comments kept.
* ``traj OUT``: the trajectory as TUM (camera-to-world, with timestamps) or KITTI (N x 12).

OUT is checked by :mod:`tomgs_formats.outputs` first: an export never replaces what tomgs did not
write (a non-empty folder without the export marker, an existing file) unless ``overwrite``, and
never a workspace or a part of one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tomgs_formats import trajectory as traj_io
from tomgs_formats.colmap import read_colmap_model, write_colmap_model
from tomgs_formats.frames import read_camera, read_enhanced, read_frames
from tomgs_formats.images import write_png
from tomgs_formats.manifest import StageResult
from tomgs_formats.outputs import EXPORT_MARKER, check_output_dir, check_output_file, write_marker
from tomgs_formats.splat_ply import read_splat_ply, write_splat_ply
from tomgs_formats.workspace import Workspace, atomic_dir
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.stages.common import load_trajectory
from tomgs_recon.stages import checks


EXPORT_KINDS = ("colmap", "ply", "traj")


@dataclass
class ExportConfig:
    kind: str
    """colmap | ply | traj"""
    out: str
    """output path (outside the workspace)"""
    layout: str = "dc"
    """ply: dc (SH degree 0, 14 floats + extras) | full (62-float graphdeco)"""
    colormap: str = "gray"
    """ply: colour of the map's value (gray | inferno | ironbow | magma | ...)"""
    traj_format: str = "tum"
    """traj: tum | kitti"""
    max_points: int = 100_000
    """colmap: cap on exported 3D points"""
    min_opacity: float = 0.5
    """colmap: Gaussians below this opacity are not exported as points"""
    include_frozen: bool = False
    """colmap: also export flat-field (repeated) frames"""
    overwrite: bool = False
    """replace an OUT that tomgs did not write (never a workspace)"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        from tomgs_recon.mapping.radiometry import COLORMAPS
        if self.kind not in EXPORT_KINDS:
            raise InputError(f"unknown export kind {self.kind!r} (colmap|ply|traj)")
        checks.one_of("layout", self.layout, ("dc", "full"))
        checks.one_of("colormap", self.colormap, COLORMAPS)
        checks.one_of("--format", self.traj_format, ("tum", "kitti"))
        checks.at_least("max_points", self.max_points, 0)
        checks.within("min_opacity", self.min_opacity, 0.0, 1.0)


def _map_points(ws: Workspace, cfg: ExportConfig) -> tuple[np.ndarray, np.ndarray] | None:
    if ws.splats_ply.exists():
        d = read_splat_ply(ws.splats_ply)
        keep = 1.0 / (1.0 + np.exp(-np.asarray(d["opacity_logits"]))) >= cfg.min_opacity
        xyz, gray = np.asarray(d["means"])[keep], np.clip(np.asarray(d["gray"])[keep], 0, 1)
    elif ws.sparse_dir.exists():
        m = read_colmap_model(ws.sparse_dir)
        xyz, gray = m.points_xyz, m.points_rgb.mean(axis=1) / 255.0
    else:
        return None
    if len(xyz) > cfg.max_points:
        sel = np.random.default_rng(0).choice(len(xyz), cfg.max_points, replace=False)
        xyz, gray = xyz[np.sort(sel)], gray[np.sort(sel)]
    return xyz, gray


def export_colmap(ws: Workspace, cfg: ExportConfig) -> dict:
    out = check_output_dir(cfg.out, EXPORT_MARKER, cfg.overwrite)
    cam = read_camera(ws)
    frames = read_frames(ws)
    _, T_cw = load_trajectory(ws)
    if len(T_cw) != len(frames):
        raise InputError(f"{ws.trajectory_txt}: {len(T_cw)} poses for {len(frames)} frames")
    pts = _map_points(ws, cfg)
    sel = [f for f in frames if not f.dropout and (cfg.include_frozen or not f.frozen)
           and np.isfinite(T_cw[f.index]).all()]  # frames SfM did not register have no pose
    names = [f"{Path(f.name).stem}.png" for f in sel]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{ws.frames_json}: several frames export as {dup[0]} (frame names must be unique)")
    with atomic_dir(out) as tmp:
        write_marker(tmp, EXPORT_MARKER, {"kind": "colmap", "workspace": str(ws.root.resolve())})
        (tmp / "images").mkdir()
        for f, name in zip(sel, names):
            g = read_enhanced(ws, f.index)
            write_png(tmp / "images" / name, cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
        write_colmap_model(tmp / "sparse" / "0", cam, names, T_cw[[f.index for f in sel]],
                           None if pts is None else pts[0], None if pts is None else pts[1])
    return {"images": len(names), "points3D": 0 if pts is None else int(len(pts[0])), "out": str(out)}


def export_ply(ws: Workspace, cfg: ExportConfig) -> dict:
    if not ws.splats_ply.exists():
        raise MissingArtifactError(f"{ws.splats_ply}: missing (run `tomgs map` first)")
    check_output_file(cfg.out, cfg.overwrite)
    from tomgs_recon.mapping.radiometry import colormap

    d = read_splat_ply(ws.splats_ply)
    rgb = None if cfg.colormap == "gray" else colormap(d["gray"], cfg.colormap)
    write_splat_ply(cfg.out, d["means"], d["quats"], d["log_scales"], d["opacity_logits"], d["gray"],
                    layout=cfg.layout, rgb=rgb, extra=d["extra"],
                    comments=d["comments"] + ([f"tomgs colormap: {cfg.colormap}"] if rgb is not None else []))
    return {"gaussians": int(len(d["means"])), "layout": cfg.layout, "colormap": cfg.colormap,
            "extra": sorted(d["extra"]), "out": cfg.out}


def export_traj(ws: Workspace, cfg: ExportConfig) -> dict:
    t, T_wc = traj_io.read_tum(ws.trajectory_txt) if ws.trajectory_txt.exists() else (None, None)
    if t is None:
        raise MissingArtifactError(f"{ws.trajectory_txt}: missing (run `tomgs track` first)")
    if cfg.traj_format not in ("tum", "kitti"):
        raise InputError(f"unknown trajectory format {cfg.traj_format!r} (tum|kitti)")
    check_output_file(cfg.out, cfg.overwrite)
    if cfg.traj_format == "tum":
        traj_io.write_tum(cfg.out, t, T_wc)
    elif cfg.traj_format == "kitti":
        traj_io.write_kitti(cfg.out, T_wc)
    else:
        raise InputError(f"unknown trajectory format {cfg.traj_format!r} (tum|kitti)")
    return {"poses": int(len(t)), "format": cfg.traj_format, "out": cfg.out}


def run(ws: Workspace, cfg: ExportConfig) -> StageResult:
    import time

    cfg.check()
    fns = {"colmap": export_colmap, "ply": export_ply, "traj": export_traj}
    t0 = time.perf_counter()
    figs = fns[cfg.kind](ws, cfg)
    return StageResult(f"export {cfg.kind}", figs, skipped=False, seconds=time.perf_counter() - t0)
