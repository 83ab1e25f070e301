"""Focal length from long point tracks: the SfM model's intrinsics re-adjusted on KLT tracks.

SIFT matches between the frames of a forward walk are short-lived (scale and viewpoint change
break them after a few frames), and short tracks see too little of the camera's rotation to fix the
focal length: on a simulated corridor walk (yaw +-14 deg, exact projections, 0.5 px noise) tracks
over +-3 frames of the 40-frame subset raise the reprojection error by 0.04-0.08 % with the focal
length held 5 % off, tracks over every frame that sees the point by 0.54 % (bench/RESULTS.md).
Pyramidal Lucas-Kanade tracking from frame to frame keeps a point as long as it stays in view, so
its tracks span many more frames.

:func:`refine_on_tracks` triangulates such tracks with the SfM model's poses and camera, then
bundle-adjusts poses, points, focal length and radial terms together (principal point fixed), with
the track observations as the only measurements.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from tomgs_recon.tracking.sfm import COLMAP_PIXEL_SHIFT, _pycolmap, bundle_adjust


@dataclass
class TrackCalibConfig:
    """Long-track refinement parameters (project values)."""

    max_corners: int = 1200
    """corners kept per frame (new ones seeded where tracks were lost)"""
    min_distance: int = 7
    """px at 320 px wide: spacing of the corners"""
    quality: float = 0.005
    """corner quality relative to the frame's best (low-contrast thermal frames)"""
    win: int = 21
    """px at 320 px wide: Lucas-Kanade window"""
    levels: int = 3
    """pyramid levels"""
    fb_max_px: float = 0.5
    """px at 320 px wide: forward-backward disagreement above which a track ends"""
    min_track: int = 4
    """frames a track must span to be used"""
    max_reproj_px: float = 2.0
    """px at 320 px wide: observations reprojecting worse after triangulation are dropped"""
    rounds: int = 2
    """bundle adjustment rounds (outliers removed between them)"""
    border_px: float = 8.0
    """px at 320 px wide: observations this close to the image border are dropped (the window leaves the image)"""
    keep_sfm: bool = True
    """the SfM model's own points and observations stay in the adjustment beside the tracks"""


def klt_tracks(images, mask: np.ndarray | None = None, cfg: TrackCalibConfig | None = None):
    """``(uv, seen)``: (T, N, 2) pixel positions and (T, N) bool of T tracks over the N uint8
    ``images`` in time order, followed frame to frame by pyramidal Lucas-Kanade with a
    forward-backward check; lost tracks are replaced by new corners where none are near."""
    cfg = cfg or TrackCalibConfig()
    n = len(images)
    h, w = images[0].shape
    k = w / 320.0
    win = (max(5, int(round(cfg.win * k))) | 1,) * 2
    mind = max(2, int(round(cfg.min_distance * k)))
    fb = cfg.fb_max_px * k
    lk = dict(winSize=win, maxLevel=cfg.levels, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    base = np.full((h, w), 255, np.uint8) if mask is None else np.where(np.asarray(mask) > 0, 255, 0).astype(np.uint8)
    uv = np.full((0, n, 2), np.nan)  # per track and frame, NaN where unseen
    live = np.zeros((0, 2), np.float32)
    live_id = np.zeros(0, np.int64)
    prev = None
    for i in range(n):  # frame to frame; every step is vectorised over the tracks
        img = np.ascontiguousarray(images[i])
        if prev is not None and len(live):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, live.reshape(-1, 1, 2), None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, nxt, None, **lk)
            nxt, back = nxt.reshape(-1, 2), back.reshape(-1, 2)
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - live, axis=1) < fb)
            ok &= (nxt[:, 0] >= 0) & (nxt[:, 0] <= w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] <= h - 1)
            q = np.round(np.where(ok[:, None], nxt, 0)).astype(int)
            ok &= base[np.clip(q[:, 1], 0, h - 1), np.clip(q[:, 0], 0, w - 1)] > 0
            live, live_id = nxt[ok], live_id[ok]
            uv[live_id, i] = live
        free = base.copy()
        for p in np.round(live).astype(int):  # occupied disks (OpenCV draws one at a time)
            cv2.circle(free, (int(p[0]), int(p[1])), mind, 0, -1)
        want = cfg.max_corners - len(live)
        new = cv2.goodFeaturesToTrack(img, want, cfg.quality, mind, mask=free, blockSize=7) if want > 0 else None
        if new is not None:
            new = new.reshape(-1, 2).astype(np.float32)
            block = np.full((len(new), n, 2), np.nan)
            block[:, i] = new
            live_id = np.concatenate([live_id, np.arange(len(uv), len(uv) + len(new))])
            uv = np.concatenate([uv, block])
            live = np.concatenate([live, new])
        prev = img
    seen = np.isfinite(uv[..., 0])
    keep = seen.sum(1) >= cfg.min_track
    return uv[keep], seen[keep]


def triangulate_tracks(xn: np.ndarray, seen: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
    """(T, 3) world points of tracks with normalised image coordinates ``xn`` (T, N, 2) seen in
    frames ``seen`` (T, N) by cameras ``T_cw`` (N, 4, 4): the linear (DLT) multi-view solution,
    all tracks in one batched SVD (rows of unseen frames are zero)."""
    P = T_cw[:, :3, :4]
    x = np.where(seen[..., None], xn, 0.0)
    a1 = x[..., 0:1] * P[None, :, 2, :] - P[None, :, 0, :]
    a2 = x[..., 1:2] * P[None, :, 2, :] - P[None, :, 1, :]
    A = np.concatenate([a1, a2], axis=1) * np.concatenate([seen, seen], axis=1)[..., None]
    v = np.linalg.svd(A)[2][:, -1, :]
    return v[:, :3] / np.where(np.abs(v[:, 3:]) > 1e-12, v[:, 3:], 1e-12)


def refine_on_tracks(rec, images, mask: np.ndarray | None = None, cfg: TrackCalibConfig | None = None):
    """``(reconstruction, figures)``: a new pycolmap reconstruction with the registered frames of the
    SfM model ``rec`` (images named by their position in ``images``, as :func:`run_sfm` names them),
    its camera, and the KLT tracks of ``images`` (uint8 feature images) triangulated and
    bundle-adjusted with focal length and radial terms free (with the model's own SIFT observations
    when ``cfg.keep_sfm``); None when too few tracks survive."""
    cfg = cfg or TrackCalibConfig()
    pycolmap = _pycolmap()
    t0 = time.perf_counter()
    names = {im.name: im for im in rec.images.values() if im.has_pose}
    idx = [i for i in range(len(images)) if f"{i:06d}.png" in names]
    if len(idx) < 5:
        return None, {"track_reason": f"{len(idx)} registered frames"}
    uv, seen = klt_tracks([images[i] for i in idx], mask, cfg)
    t_track = time.perf_counter()
    out, figs = adjust_with_tracks(rec, [f"{i:06d}.png" for i in idx], uv, seen, cfg)
    figs.update({"track_s": round(t_track - t0, 2), "track_ba_s": round(time.perf_counter() - t_track, 2)})
    return out, figs


def adjust_with_tracks(rec, names: list[str], uv: np.ndarray, seen: np.ndarray, cfg: TrackCalibConfig | None = None):
    """``(reconstruction, figures)`` of :func:`refine_on_tracks` for given tracks: ``uv`` (T, N, 2)
    pixel positions (OpenCV convention), ``seen`` (T, N), in the posed images ``names`` (N) of the
    model ``rec``; None (and the reason) when fewer than 50 tracks triangulate."""
    cfg = cfg or TrackCalibConfig()
    pycolmap = _pycolmap()
    byname = {im.name: im for im in rec.images.values() if im.has_pose}
    idx = list(range(len(names)))
    cam = rec.cameras[sorted(rec.cameras.keys())[0]]
    T = np.stack([np.vstack([byname[nm].cam_from_world().matrix(), [0, 0, 0, 1]]) for nm in names])
    w, h = cam.width, cam.height
    k = w / 320.0
    ncam = pycolmap.Camera(camera_id=1, model=cam.model, width=cam.width, height=cam.height, params=list(cam.params))
    flat = np.where(seen[..., None], uv, 0.0).reshape(-1, 2) + COLMAP_PIXEL_SHIFT
    xn = np.asarray(ncam.cam_from_img(flat), np.float64).reshape(uv.shape)
    seen = seen & np.isfinite(xn).all(-1)  # outside the radial model's invertible range
    xn = np.where(seen[..., None], xn, 0.0)
    X = triangulate_tracks(xn, seen, T)
    fin = np.isfinite(X).all(1)
    X = np.where(fin[:, None], X, 0.0)
    seen &= fin[:, None]
    pc = np.einsum("nij,tj->tni", T[:, :3, :3], X) + T[None, :, :3, 3]
    proj = np.asarray(ncam.img_from_cam(pc.reshape(-1, 3)), np.float64).reshape(uv.shape) - COLMAP_PIXEL_SHIFT
    err = np.linalg.norm(proj - np.where(seen[..., None], uv, 0.0), axis=-1)
    b = cfg.border_px * k
    inside = (uv[..., 0] >= b) & (uv[..., 0] <= w - 1 - b) & (uv[..., 1] >= b) & (uv[..., 1] <= h - 1 - b)
    good = seen & inside & (pc[..., 2] > 1e-3) & (err < cfg.max_reproj_px * k)
    ok = good.sum(1) >= cfg.min_track
    uv, good, X = uv[ok], good[ok], X[ok]
    if len(X) < 50:
        return None, {"track_reason": f"{len(X)} tracks triangulated"}
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(ncam)
    refs: dict[int, list] = {}
    sfm_refs: dict[int, list] = {}
    for j in idx:
        sel = np.flatnonzero(good[:, j])
        kps = uv[sel, j] + COLMAP_PIXEL_SHIFT
        old = [p for p in byname[names[j]].points2D if p.has_point3D()] if cfg.keep_sfm else []
        if old:
            kps = np.concatenate([kps, np.array([p.xy for p in old])])
        img = pycolmap.Image(name=names[j], keypoints=kps, camera_id=1, image_id=j + 1)
        out.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(T[j, :3, :4])))
        for kp, t in enumerate(sel):
            refs.setdefault(int(t), []).append(pycolmap.TrackElement(j + 1, kp))
        for kp, p in enumerate(old, start=len(sel)):
            sfm_refs.setdefault(int(p.point3D_id), []).append(pycolmap.TrackElement(j + 1, kp))
    for t, el in refs.items():
        out.add_point3D(X[t], pycolmap.Track(el))
    for p, el in sfm_refs.items():
        if len(el) >= 2:
            out.add_point3D(rec.points3D[p].xyz, pycolmap.Track(el))
    for r in range(cfg.rounds):
        bundle_adjust(out, refine_focal=True)
        if r + 1 < cfg.rounds:
            pycolmap.ObservationManager(out).filter_all_points3D(cfg.max_reproj_px * k, 0.5)
    out.update_point_3d_errors()
    span = good.sum(1)
    figs = {"tracks": int(len(X)), "track_frames_median": float(np.median(span)),
            "track_frames_p90": float(np.percentile(span, 90)), "track_points3D": int(out.num_points3D()),
            "track_reproj_px": round(float(out.compute_mean_reprojection_error()), 4)}
    return out, figs


