"""Posing methods of ``tomgs track`` besides the flow tracker: ``--method sfm`` (pycolmap on the
enhanced frames), ``--method auto`` (sfm for photo sets, flow for video; sfm again when the flow
tracker's main component misses many frames, kept only when it poses more frames than that
component), and imported poses (``--from-colmap DIR``, ``--from-tum FILE``).

They write the same ``WS/tracking/`` artifacts as the flow tracker:

* ``trajectory.txt`` -- TUM, the posed frames only: frames SfM did not register (or an import
  lacks) are listed in ``keyframes.json["unregistered"]``, never invented;
* ``sparse/0/`` -- COLMAP model of the posed frames (PINHOLE working camera) with the SfM points;
* ``keyframes.json`` -- every posed frame is a keyframe (``consistent_fraction`` = share of pixels
  with sparse depth), plus ``unregistered``, ``method`` and ``method_reason``;
* ``depth/NNNNNN.npy`` + ``_valid.png`` -- per keyframe, the sparse points it observes densified
  (:func:`tomgs_recon.tracking.sfm.sparse_depth`; valid only near observations). Imported poses
  without points get their points triangulated from feature matches with the poses held fixed.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tomgs_formats.colmap import read_colmap_model, write_colmap_model
from tomgs_formats.depthmaps import write_depth
from tomgs_formats.images import write_png
from tomgs_formats.keyframes import Keyframe, KeyframesDoc, write_keyframes
from tomgs_formats.trajectory import read_tum, write_tum
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.errors import InputError, TrackingFailure
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.tracking.sfm import SfmConfig, choose_method, run_sfm, sparse_depth, triangulate

log = logging.getLogger("tomgs")
METHODS = ("auto", "flow", "sfm")


@dataclass
class PoseSet:
    """Poses of some frames plus sparse structure, ready to be written as ``tracking/``."""

    T_cw: np.ndarray
    """(N, 4, 4), NaN where not posed"""
    points_xyz: np.ndarray
    """(M, 3)"""
    points_gray: np.ndarray
    """(M,) uint8"""
    observations: list
    """per frame (uv [k,2], point index [k]) or None"""
    figures: dict = field(default_factory=dict)

    @property
    def posed(self) -> np.ndarray:
        return np.isfinite(self.T_cw).all(axis=(1, 2))


def write_tracking(ws: Workspace, pose: PoseSet, frames, camera, method: str, reason: str,
                   text: bool = False, max_gap_px: float = 24.0) -> dict:
    """Write ``WS/tracking/`` (module docstring) atomically; returns the stage figures."""
    n = len(frames)
    posed = pose.posed
    idx = np.flatnonzero(posed)
    if len(idx) < 2:
        raise TrackingFailure(f"track: only {len(idx)} of {n} frames posed ({method}); nothing to map")
    names = [f"{frame_stem(f.index)}.png" for f in frames]
    ts = np.array([f.timestamp for f in frames])
    unreg = [int(i) for i in np.flatnonzero(~posed)]
    with atomic_dir(ws.tracking_dir) as tmp:
        write_tum(tmp / ws.trajectory_txt.name, ts[idx], invert_pose(pose.T_cw[idx]))
        write_colmap_model(tmp / ws.sparse_dir.relative_to(ws.tracking_dir), camera, [names[i] for i in idx], pose.T_cw[idx],
                           pose.points_xyz, pose.points_gray, text=text)
        ddir = tmp / ws.tracking_depth_dir.name
        ddir.mkdir()
        kfs, fracs = [], []
        for i in idx:
            uv, ids = pose.observations[i] if pose.observations[i] is not None else (None, None)
            d, v = sparse_depth(pose.T_cw[i], pose.points_xyz, uv, ids, camera.width, camera.height, max_gap_px)
            write_depth(ws.tracking_depth(frames[i].index, ddir), d)
            write_png(ws.tracking_valid(frames[i].index, ddir), (v * 255).astype(np.uint8))
            fracs.append(float(v.mean()))
            kfs.append(Keyframe(int(frames[i].index), names[i], float(ts[i]), fracs[-1]))
        write_keyframes(tmp / ws.keyframes_json.name, KeyframesDoc(
            kfs, [], [], unreg, camera.to_dict(), method=method, method_reason=reason))
    figs = {"method": method, "method_reason": reason, "frames": n, "registered": int(len(idx)),
            "registered_fraction": round(len(idx) / n, 4), "unregistered": len(unreg),
            "keyframes": int(len(idx)), "points3D": int(len(pose.points_xyz)),
            "depth_fraction": round(float(np.mean(fracs)), 4), **pose.figures}
    if unreg:
        log.warning(f"track ({method}): {len(unreg)} of {n} frames not posed and left out "
                    f"(frames {_ranges(unreg)}); they are neither mapped nor held out")
    return figs


def _ranges(ids: list[int]) -> str:
    out, start = [], None
    for k, i in enumerate(ids):
        if start is None:
            start = i
        if k + 1 == len(ids) or ids[k + 1] != i + 1:
            out.append(f"{start}" if start == i else f"{start}-{i}")
            start = None
    return ", ".join(out[:8]) + (" ..." if len(out) > 8 else "")


def sfm_poses(images: np.ndarray, camera, usable: np.ndarray, mask, cfg: SfmConfig) -> PoseSet:
    """pycolmap SfM on the usable frames with the working (undistorted pinhole) camera held fixed."""
    sel = np.flatnonzero(usable)
    res = run_sfm([images[i] for i in sel], "PINHOLE", [camera.fx, camera.fy, camera.cx, camera.cy],
                  refine=False, cfg=cfg, mask=mask)
    n = len(images)
    T = np.full((n, 4, 4), np.nan)
    obs: list = [None] * n
    weak = []
    for k, i in enumerate(sel):
        if not res.registered[k]:
            continue
        o = res.observations[k] if k < len(res.observations) else None
        if o is None or len(o[1]) < cfg.min_frame_points:
            weak.append(int(i))     # registered, but after the final filtering it sees (almost) no point
            continue
        T[i] = res.T_cw[k]
        obs[i] = o
    if weak:
        log.warning(f"track (sfm): {len(weak)} registered frames observe fewer than {cfg.min_frame_points} "
                    f"model points and are left out (frames {_ranges(weak)})")
    figs = {"sfm_" + k: v for k, v in res.figures.items() if k in ("matching", "models", "features_s",
                                                                   "matching_s", "mapping_s", "reproj_error_px")}
    return PoseSet(T, res.points_xyz, res.points_gray, obs, figs)


def imported_poses(frames, camera, images: np.ndarray, usable: np.ndarray, mask, from_colmap: str | None,
                   from_tum: str | None, cfg: SfmConfig) -> PoseSet:
    """Poses from a COLMAP model (matched by image name stem: the workspace name or the original
    file's) or a TUM file (matched by timestamp, 1 ms). Points are triangulated from feature matches
    with the poses held fixed (a model's own points carry no tracks here, and a TUM file has none),
    so every keyframe gets the observations its sparse depth needs."""
    n = len(frames)
    T = np.full((n, 4, 4), np.nan)
    n_model = 0
    if from_colmap:
        m = read_colmap_model(Path(from_colmap))
        by_stem = {Path(nm).stem: k for k, nm in enumerate(m.names)}
        for i, f in enumerate(frames):
            k = by_stem.get(Path(f.name).stem, by_stem.get(Path(f.source).stem if f.source else ""))
            if k is not None:
                T[i] = m.T_cw[k]
        if not np.isfinite(T).all(axis=(1, 2)).any():
            raise InputError(f"{from_colmap}: no image name matches a workspace frame "
                             f"(e.g. {m.names[0] if m.names else '-'} vs {frames[0].name})")
        n_model = len(m.points_xyz)
        where = str(from_colmap)
    else:
        t, T_wc = read_tum(Path(from_tum))
        ts = np.array([f.timestamp for f in frames])
        j = np.abs(t[None, :] - ts[:, None]).argmin(axis=1)
        ok = np.abs(t[j] - ts) < 1e-3
        if not ok.any():
            raise InputError(f"{from_tum}: no timestamp matches a workspace frame within 1 ms "
                             f"(file {t[0]:.3f}..{t[-1]:.3f} s, frames {ts[0]:.3f}..{ts[-1]:.3f} s)")
        T[ok] = invert_pose(T_wc[j[ok]])
        where = str(from_tum)
    posed = np.isfinite(T).all(axis=(1, 2)) & usable
    T[~posed] = np.nan
    sel = np.flatnonzero(posed)
    tri = triangulate([images[i] for i in sel], [camera.fx, camera.fy, camera.cx, camera.cy], T[sel], cfg, mask)
    obs: list = [None] * n
    for k, i in enumerate(sel):
        obs[i] = tri.observations[k]
    pts, gray = tri.points_xyz, tri.points_gray
    figs = {"imported_from": where, "triangulated_points": int(len(pts)), "model_points": n_model}
    return PoseSet(T, pts, gray, obs, figs)


def track_with_method(ws: Workspace, cfg, flow_work) -> dict:
    """``work`` of the track stage for every ``--method`` / import option (``flow_work`` runs and
    writes the flow tracker)."""
    from tomgs_recon.stages.track import _load

    imported = cfg.from_colmap or cfg.from_tum
    if cfg.method == "flow" and not imported:
        return {"method": "flow", **flow_coverage(flow_work())}
    frames, camera, images, mask = _load(ws)
    usable = ~np.array([f.no_info for f in frames])
    if imported:
        pose = imported_poses(frames, camera, images, usable, mask, cfg.from_colmap, cfg.from_tum, cfg.sfm)
        return write_tracking(ws, pose, frames, camera, "import", f"poses from {imported}", cfg.text)
    if cfg.method == "sfm":
        method, reason = "sfm", "--method sfm"
    else:
        ts = np.array([f.timestamp for f in frames])
        method, reason = choose_method(ts[usable], images.subset(np.flatnonzero(usable)), cfg.choice)
    flow_figs = None
    if method == "flow":
        try:
            flow_figs = flow_coverage(flow_work())
        except TrackingFailure as e:
            reason = f"the flow tracker failed ({e}); retried with sfm"
        else:
            outside = 1.0 - flow_figs["main_fraction"]
            if outside <= cfg.choice.fallback_lost_fraction:
                return {"method": "flow", "method_reason": reason, **flow_figs}
            reason = (f"the flow tracker's main component holds {100 * flow_figs['main_fraction']:.0f} % of "
                      f"the frames (< {100 * (1 - cfg.choice.fallback_lost_fraction):.0f} %); retried with sfm")
        log.warning(f"track: {reason}")
    try:
        pose = sfm_poses(images, camera, usable, mask, cfg.sfm)
    except TrackingFailure as e:
        if flow_figs is None:
            raise
        log.warning(f"track: sfm failed ({e}); kept the flow result")
        return {"method": "flow", "method_reason": f"{reason}; sfm failed ({e}): kept the flow result",
                **flow_figs}
    if flow_figs is not None and int(pose.posed.sum()) <= flow_figs["main_component_frames"]:
        # the flow result (already written) poses more frames in one model: keep it
        why = (f"{reason}; sfm posed {int(pose.posed.sum())} frames, not more than the flow tracker's "
               f"main component ({flow_figs['main_component_frames']}): kept the flow result")
        log.warning(f"track: {why}")
        return {"method": "flow", "method_reason": why, "sfm_registered": int(pose.posed.sum()), **flow_figs}
    return write_tracking(ws, pose, frames, camera, "sfm", reason, cfg.text)


def flow_coverage(figs: dict) -> dict:
    """The flow tracker's figures with what it posed: ``registered`` counts the frames of every
    component (each is a model of its own, as COLMAP's ``sparse/N``), ``main_component_frames``
    those of the main one (what map, render and eval use); fractions of all frames. Frames of a
    lost range that relocalisation re-linked are in a component; only the others are missing."""
    n = max(1, int(figs.get("frames", 1)))
    main = int(figs.get("main_component_frames", n - figs.get("failed_frames", 0)))
    registered = n - int(figs.get("unposed_frames", 0)) if "unposed_frames" in figs else main
    return {**figs, "registered": registered, "registered_fraction": round(registered / n, 4),
            "main_component_frames": main, "main_fraction": round(main / n, 4)}
