"""``tomgs calibrate WS``: self-calibration (focal length, radial distortion) from the frames.

Two entry points share :func:`tomgs_recon.tracking.self_calibration.self_calibrate`:

* :func:`self_calibrate_input` -- ``tomgs ingest`` without a calibration file: a subset of the
  input frames at their own size (dead frames left out; chosen from evenly strided candidates by
  :func:`~tomgs_recon.tracking.self_calibration.candidate_frames`) gives a radtan calibration
  (k1, k2, principal point at the centre) that ingest then undistorts with as if it had been read
  from a file; when SfM fails, the ``--fov-deg`` guess is used instead, with a warning.
* :func:`run` -- an ingested workspace: the subset of ``WS/raw`` (already undistorted with the
  current ``camera.json``) starts from the current camera; the focal length is replaced and any
  residual radial distortion is removed from ``WS/raw`` (and ``mask.png``), so the later stages
  see a pinhole camera again. ``camera.json``'s ``original`` keeps the earlier record and gains
  ``self_calibration`` (method, focal, radial terms, residual, frames used and registered).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from tomgs_formats.calibration import Calibration, build_undistorter
from tomgs_formats.frames import read_camera, read_camera_original, read_frames, write_camera
from tomgs_formats.images import read_image, write_png
from tomgs_formats.manifest import Manifest, StageResult, run_stage
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.enhance.dropout import dropout_reason
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.tracking.self_calibration import (SelfCalibConfig, SelfCalibration, candidate_frames, guess,
                                                   self_calibrate)
from tomgs_recon.stages import checks

SOURCE = "self-calibration"


@dataclass
class CalibrateConfig:
    """``tomgs calibrate`` options (algorithm defaults in :class:`SelfCalibConfig`)."""

    model: str = "RADIAL"
    """RADIAL (f, k1, k2) | SIMPLE_RADIAL (f, k1); principal point fixed"""
    max_frames: int = 40
    """the SfM subset: at most this many frames (chosen as SelfCalibConfig.subset says)"""
    fov_deg: float | None = None
    """start (horizontal field of view); default: the current camera.json focal"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("model", self.model, ("RADIAL", "SIMPLE_RADIAL"))
        checks.at_least("max_frames", self.max_frames, 2)
        checks.within("fov_deg", self.fov_deg, 1.0, 179.0, allow_none=True)


def calibration_of(sc: SelfCalibration) -> Calibration:
    """The estimate as a radtan :class:`Calibration` (k1, k2, p1 = p2 = 0)."""
    k = list(sc.radial) + [0.0] * (2 - len(sc.radial))
    return Calibration(sc.focal, sc.focal, sc.cx, sc.cy, sc.width, sc.height,
                       "radtan" if any(k) else "none", [k[0], k[1], 0.0, 0.0] if any(k) else [], SOURCE)


def calibration_record(sc: SelfCalibration) -> dict:
    """The ``self_calibration`` block of ``camera.json`` (and of the manifest figures)."""
    how = "pycolmap incremental SfM, intrinsics refined in bundle adjustment"
    how += " and again with long KLT tracks" if "track_focal_px" in sc.figures else ""
    rec = {"self_calibrated": sc.ok, "method": f"{how}, principal point fixed" if sc.ok else "field-of-view guess",
           "size": f"{sc.width}x{sc.height}", "focal_px": round(sc.focal, 3), "cx": sc.cx, "cy": sc.cy,
           "radial": [round(v, 6) for v in sc.radial],
           "residual_px": None if not math.isfinite(sc.residual_px) else round(sc.residual_px, 4),
           "frames_used": sc.frames_used, "frames_registered": sc.registered, "summary": sc.summary()}
    if sc.reason:
        rec["reason"] = sc.reason
    if sc.figures.get("tried"):
        rec["feature_images"] = {"used": sc.figures.get("features"), "runs": sc.figures["tried"]}
    rec["start_fov_deg"] = sc.figures.get("fov_deg")
    if "fov_deg_estimated" in sc.figures:
        rec["fov_deg"] = sc.figures["fov_deg_estimated"]
    if "track_focal_px" in sc.figures:
        rec["long_tracks"] = {"tracks": sc.figures.get("tracks"), "sfm_focal_px": sc.figures.get("sfm_focal_px"),
                              "sfm_residual_px": sc.figures.get("sfm_residual_px"),
                              "median_frames": sc.figures.get("track_frames_median"),
                              "seconds": round(sc.figures.get("track_s", 0.0) + sc.figures.get("track_ba_s", 0.0), 1)}
    if "focal_rise_pct" in sc.figures:
        rec["focal_profile"] = {"step": sc.figures["profile_step"], "residual_px": sc.figures["focal_profile"],
                                "rise_pct": sc.figures["focal_rise_pct"], "weak": sc.figures["focal_weak"]}
    return rec


def self_calibrate_input(seq, fov_deg: float, run_sfm: bool = True, cfg: SelfCalibConfig | None = None):
    """(Calibration, SelfCalibration) for an input without a calibration file (see module docstring)."""
    cfg = cfg or SelfCalibConfig(fov_deg=fov_deg)
    n = len(seq)
    want = set(candidate_frames(n, cfg))
    frames, idx, size = [], [], None
    for i, (_, _, img) in enumerate(seq.iter_frames()):
        size = size or (img.shape[1], img.shape[0])
        if i in want and dropout_reason(img) is None:
            frames.append(np.asarray(img))
            idx.append(i)
    if size is None:
        raise InputError(f"{seq.where}: no frames")
    if not run_sfm:
        sc = guess(size[0], size[1], fov_deg, "self-calibration disabled", idx)
    else:
        sc = self_calibrate(frames, idx, cfg) if len(frames) >= 2 else guess(size[0], size[1], fov_deg,
                                                                             "fewer than 2 usable frames", idx)
    return calibration_of(sc), sc


def _subset(ws: Workspace, frames, cfg: SelfCalibConfig):
    pick = [frames[i] for i in candidate_frames(len(frames), cfg)]
    imgs, idx = [], []
    for f in pick:
        p = ws.raw_frame(f.index)
        if not p.exists():
            raise MissingArtifactError(f"{p}: raw frame missing (rerun `tomgs ingest`)")
        im = read_image(p)
        if dropout_reason(im) is None and not f.frozen:
            imgs.append(im)
            idx.append(f.index)
    return imgs, idx


def run(ws: Workspace, cfg: CalibrateConfig | None = None, force: bool = False) -> StageResult:
    cfg = cfg or CalibrateConfig()
    cfg.check()
    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    # camera.json and raw/ are both read and rewritten here, so they cannot be fingerprinted inputs:
    # the stage is up to date while the ingest that made them is unchanged (a new ingest resets them)
    ingest_rec = Manifest(ws).stage("ingest") or {}
    params = {**asdict(cfg), "ingest": [ingest_rec.get("fingerprint"), ingest_rec.get("finished")]}
    inputs = [ws.frames_json]

    def work() -> dict:
        if not ws.frames_json.exists() or not ws.camera_json.exists():
            raise MissingArtifactError(f"{ws.frames_json}: missing (run `tomgs ingest` first)")
        frames = read_frames(ws)
        cam = read_camera(ws)
        scfg = SelfCalibConfig(model=cfg.model, max_frames=cfg.max_frames,
                               fov_deg=cfg.fov_deg or math.degrees(2 * math.atan(0.5 * cam.width / cam.fx)))
        imgs, idx = _subset(ws, frames, scfg)
        mask = read_image(ws.mask_png) if ws.mask_png.exists() else None
        sc = self_calibrate(imgs, idx, scfg, mask=mask, focal0=None if cfg.fov_deg else 0.5 * (cam.fx + cam.fy),
                            principal=(cam.cx, cam.cy))
        if not sc.ok:
            raise InputError(f"{ws.raw_dir}: self-calibration failed ({sc.reason}); camera.json unchanged")
        und = build_undistorter(calibration_of(sc))
        if und.map1 is not None:  # residual distortion: undistort raw/ (and the mask) in place
            with atomic_dir(ws.raw_dir) as tmp:
                for f in frames:
                    write_png(tmp / f"{frame_stem(f.index)}.png", und.apply(read_image(ws.raw_frame(f.index))))
            if mask is not None:
                write_png(ws.mask_png, np.where(und.apply(mask, nearest=True) > 0, 255, 0).astype(np.uint8))
        original = dict(read_camera_original(ws))
        earlier = original.pop("self_calibration", None)
        rec = calibration_record(sc)
        if earlier is not None:
            rec["earlier"] = earlier
        rec["working_camera_before"] = cam.to_dict()
        original["self_calibration"] = rec
        write_camera(ws, und.camera, original)
        return {"calibration": sc.summary(), "focal_px": round(und.camera.fx, 3),
                "focal_change_pct": round(100 * (sc.focal / cam.fx - 1), 2),
                "residual_px": rec["residual_px"], "frames_used": len(sc.frames_used),
                "frames_registered": len(sc.registered), "undistorted": und.map1 is not None,
                "seconds_sfm": round(sum(sc.figures.get(k, 0.0) for k in ("features_s", "matching_s", "mapping_s")), 1)}

    return run_stage(ws, "calibrate", params, inputs=inputs, outputs=[ws.camera_json, ws.raw_dir],
                     work=work, force=force)


def describe(original: dict) -> str | None:
    """One line on how the working camera was calibrated, from ``camera.json``'s ``original``."""
    rec = original.get("self_calibration")
    if rec:
        return rec.get("summary")
    src = original.get("source")
    return f"from {src}" if src else None

