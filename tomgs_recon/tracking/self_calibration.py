"""Self-calibration of a monocular sequence: focal length and radial distortion from the frames.

Incremental SfM (:func:`tomgs_recon.tracking.sfm.run_sfm`) on a subset of the frames with the
intrinsics refined in bundle adjustment: one focal length (square pixels), radial terms k1
(``SIMPLE_RADIAL``) or k1, k2 (``RADIAL``, default: thermal lenses often need k2; on the 45-frame
DUNR survey RADIAL gives 766.0 px against the 767.1 px of its Metashape calibration, SIMPLE_RADIAL
760.5 px), and the principal point held at the image centre (a single walk-through
rarely constrains it). The start is a field-of-view guess; when SfM registers too few frames, the
guess itself is returned, marked as such.

Feature images: the camera-fixed pattern (column stripes, pixel offsets) is removed first (the
temporal median of the frames' high-pass, :mod:`tomgs_recon.enhance.nuc`), then SIFT runs on the
tracker's locally normalised image (:mod:`tomgs_recon.tracking.tracking_image`), which is also
unchanged by a per-frame AGC gain/offset. On simulated 240-frame walks the CLAHE images of the raw
counts gave matches on the fixed pattern (matches that do not move with the scene pull the focal
length down: -9 % with the sensor pattern, -0.7 % without it on the same walk) and half as many
points; SfM then fell back to the guess on 4 of 18 walks and missed by up to 5 % elsewhere
(bench/RESULTS.md). Either kind of image alone sometimes converges to a wrong focal length with
every frame registered (one walk: +57 % on the normalised images, -0.1 % on CLAHE; another -4.9 %
on CLAHE, -0.7 % normalised), so by default both run and the estimate with the lower reprojection
error among those that registered enough frames is kept (the other is recorded).

Subset: evenly strided by default. ``subset="rotation"`` instead takes half of it at the two ends
of a pan proxy (:func:`pan_path`, the chained phase correlation of the frames' normalised images;
correlation with the true yaw 0.92-0.997 on six simulated corridor walks) from ``pool_frames``
evenly strided candidates (:func:`candidate_frames`), since focal length is observable from
rotation only. It did not help there: neither it nor 80 frames raised the focal profile's rise,
and the estimates moved as much between subsets as between reruns (bench/RESULTS.md).

Long tracks: when its focal profile is weak, the kept SfM model is bundle-adjusted once more
together with KLT tracks of the same frames (:mod:`tomgs_recon.tracking.track_calibration`), which
follow each point while it stays in view; SIFT's tracks under forward motion are short, and on
forward corridor walks the SfM focal length alone missed by up to 6 % (bench/RESULTS.md).

Radial terms map to OpenCV ``radtan`` (k1, k2, p1 = p2 = 0): COLMAP's RADIAL model is the same
polynomial in normalised coordinates.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
from tomgs_recon.tracking.sfm import SfmConfig, held_focal_error, run_sfm
from tomgs_recon.tracking.track_calibration import TrackCalibConfig, refine_on_tracks
from tomgs_recon.tracking.tracking_image import TrackingImageConfig, tracking_image

FEATURES = ("local", "clahe")


@dataclass
class SelfCalibConfig:
    """Self-calibration parameters (project values)."""

    model: str = "RADIAL"
    """RADIAL (f, k1, k2) | SIMPLE_RADIAL (f, k1)"""
    fov_deg: float = 45.0
    """horizontal field-of-view guess: SfM's start, the fallback if SfM fails (COLMAP's default start, focal
    1.2 x the larger side, is ~45 deg)"""
    max_frames: int = 40
    """the SfM subset: at most this many frames"""
    subset: str = "even"
    """even (evenly strided) | rotation (part of the subset at the extremes of the camera's panning, from
    pool_frames candidates; simulated walks: corridor 5 of 12 runs within 2 % either way, room/office 3 of 4
    against 4 of 4; bench/RESULTS.md)"""
    pool_frames: int = 120
    """rotation: the candidates, an evenly strided pool of at most this many frames"""
    extreme_share: float = 0.5
    """rotation: this share of the subset is taken at the two extremes of the pan proxy (half each), the rest
    evenly strided over the candidates"""
    extreme_gap: int = 2
    """rotation: candidates between two frames taken at the extremes, at least (so they are not neighbours)"""
    proxy_width: int = 160
    """px: the pan proxy's phase correlation runs on frames shrunk to this width"""
    max_width: int = 1024
    """wider frames are shrunk first (focal scaled back); at 320 px instead of DUNR's native 640 the focal
    came out 4 % high"""
    min_registered: float = 0.5
    """SfM must register this share of the subset (and >= 5 frames)"""
    min_frame_std: float = 1.0
    """counts: flatter frames (dead, lens cap) are left out of the subset"""
    features: str = "both"
    """both | local (fixed pattern removed, tracker's normalised image) | clahe (CLAHE of the frames as they
    are); one kind alone: the other is tried if it registers too few"""
    nuc: bool = True
    """remove the camera-fixed pattern before the feature images"""
    sfm: SfmConfig = field(default_factory=lambda: SfmConfig(max_features=2048))
    """2048 SIFT features: matching ~4x cheaper than 4096; DUNR, 40 frames: focal 769.4 px (+0.3 %) vs 772.8
    (+0.7 %)"""
    profile_step: float = 0.05
    """the estimate is re-adjusted with the focal length held this fraction lower and higher (0 = skip): the
    rise of the reprojection error says how well the data fix it"""
    tracks: str = "weak"
    """re-adjust the kept SfM model's intrinsics on long KLT tracks of the frames
    (:mod:`tomgs_recon.tracking.track_calibration`): weak (only when the SfM focal profile is flagged
    weak; always: room/office walks moved 0.2-1.4 % lower, one out of 2 %) | always | off"""
    track: TrackCalibConfig = field(default_factory=TrackCalibConfig)
    """the long-track refinement's parameters"""
    min_focal_rise_pct: float = 0.1
    """%: a smaller rise flags the focal length weakly constrained (forward corridor walks: 0.01 % at 5 %
    off, the estimate then 5 % out; room walks 0.4 %)"""


@dataclass
class SelfCalibration:
    """Estimated intrinsics in OpenCV pixel convention at the frames' full size."""

    width: int
    height: int
    focal: float
    """fx = fy (px)"""
    cx: float
    cy: float
    radial: list[float]
    """k1[, k2]"""
    method: str
    """'sfm' | 'fov-guess'"""
    residual_px: float
    """mean reprojection error (px at full size; nan for the guess)"""
    frames_used: list[int]
    """frame indices the SfM ran on"""
    registered: list[int]
    """... and those it registered"""
    reason: str = ""
    """why the guess was used (method 'fov-guess')"""
    figures: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.method == "sfm"

    def summary(self) -> str:
        if not self.ok:
            return (f"guess f={self.focal:.1f} px ({self.figures.get('fov_deg', '?')} deg field of view), "
                    f"no distortion: {self.reason}")
        k = ", ".join(f"k{i + 1} {v:+.4f}" for i, v in enumerate(self.radial))
        weak = ""
        if self.weak_focal:
            weak = (f"; focal length weakly constrained (error +{self.figures['focal_rise_pct']:.2f} % with it "
                    f"{100 * self.figures['profile_step']:.0f} % off)")
        return (f"self-calibrated f={self.focal:.1f} px ({k}), residual {self.residual_px:.2f} px, "
                f"{len(self.registered)}/{len(self.frames_used)} frames registered{weak}")

    @property
    def weak_focal(self) -> bool:
        """The reprojection error barely changes with the focal length held off the estimate (see
        :attr:`SelfCalibConfig.min_focal_rise_pct`): the sequence does not fix it well."""
        return bool(self.figures.get("focal_weak", False))


def fov_focal(width: int, fov_deg: float) -> float:
    """Focal length (px) of a horizontal field of view over ``width`` pixels."""
    if not 1.0 < fov_deg < 179.0:
        raise ValueError(f"field of view must be in (1, 179) degrees, got {fov_deg}")
    return 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)


def select_frames(n: int, max_frames: int) -> list[int]:
    """Evenly strided frame indices, at most ``max_frames``, first and last included."""
    if n <= max_frames:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, max_frames)})


def candidate_frames(n: int, cfg: SelfCalibConfig) -> list[int]:
    """Frame indices (of ``n``) that :func:`self_calibrate` should be given: the evenly strided
    subset itself, or for ``cfg.subset == "rotation"`` the larger pool it chooses from."""
    return select_frames(n, max(cfg.max_frames, cfg.pool_frames) if cfg.subset == "rotation" else cfg.max_frames)


def pan_path(frames, width: int = 160, mask: np.ndarray | None = None, ref_shift_px: float = 2.0) -> np.ndarray:
    """(N, 2) cumulative global image shift (px at the frames' size) of ``frames`` in order: the
    phase correlation of each frame's locally normalised image with a reference frame's, chained
    (the reference moves on once the shift exceeds ``ref_shift_px`` at ``width``).
    A cheap stand-in for the camera's pan and tilt (a rotation by a shifts the image by about
    f tan a; translation adds parallax, which forward motion mostly averages out)."""
    h, w = np.asarray(frames[0]).shape
    s = min(1.0, width / w)
    size = (max(16, int(round(w * s))), max(16, int(round(h * s))))
    k = size[0] / 320.0  # the tracking image's scales are pixels at 320 px wide
    tcfg = TrackingImageConfig()
    tcfg = replace(tcfg, mean_sigma=tcfg.mean_sigma * k, contrast_sigma=tcfg.contrast_sigma * k)
    m = None if mask is None else cv2.resize(np.asarray(mask, np.uint8), size, interpolation=cv2.INTER_NEAREST)
    imgs = [tracking_image(cv2.resize(np.asarray(f, np.float32), size, interpolation=cv2.INTER_AREA), tcfg, m)
            .astype(np.float32) for f in frames]
    win = cv2.createHanningWindow(size, cv2.CV_32F)
    path = np.zeros((len(imgs), 2))
    ref = 0
    for i in range(1, len(imgs)):  # one FFT correlation per frame, not per pixel
        (dx, dy), _ = cv2.phaseCorrelate(imgs[ref], imgs[i], win)
        path[i] = path[ref] + (dx, dy)
        # against a reference frame until the shift grows: summing many sub-pixel steps would sum
        # their bias towards zero
        if math.hypot(dx, dy) > ref_shift_px:
            ref = i
    return path * (w / size[0])


def rotation_subset(path: np.ndarray, max_frames: int, extreme_share: float, gap: int = 2) -> list[int]:
    """Positions (into ``path``'s frames) of a subset of at most ``max_frames``: ``extreme_share`` of
    it the frames at the two ends of the pan proxy ``path`` (its projection on its main direction;
    half from each end), the rest evenly strided, so the subset keeps its overlap from frame to
    frame and adds the largest rotations between views that focal length is observable from."""
    n = len(path)
    if n <= max_frames:
        return list(range(n))
    n_ext = int(round(np.clip(extreme_share, 0.0, 1.0) * max_frames))
    chosen = set(select_frames(n, max_frames - n_ext)) if max_frames - n_ext > 0 else set()
    p = np.asarray(path, np.float64) - np.mean(path, axis=0)
    axis = np.linalg.svd(p, full_matrices=False)[2][0]
    order = [int(i) for i in np.argsort(p @ axis, kind="stable")]
    taken = np.zeros(n, bool)
    taken[list(chosen)] = True
    for k in range(n_ext):
        ends = order if k % 2 == 0 else order[::-1]
        free = [i for i in ends if not taken[max(0, i - gap + 1):i + gap].any()] if gap > 1 else []
        i = free[0] if free else next((i for i in ends if not taken[i]), None)
        if i is None:
            break
        taken[i] = True
    return [int(i) for i in np.flatnonzero(taken)]


def guess(width: int, height: int, fov_deg: float, reason: str, frames: list[int] | None = None) -> SelfCalibration:
    """The field-of-view guess: centred principal point, no distortion."""
    return SelfCalibration(width, height, fov_focal(width, fov_deg), (width - 1) / 2.0, (height - 1) / 2.0, [],
                           "fov-guess", float("nan"), list(frames or []), [], reason, {"fov_deg": fov_deg})


def self_calibrate(frames, indices=None, cfg: SelfCalibConfig | None = None, mask: np.ndarray | None = None,
                   focal0: float | None = None, principal: tuple[float, float] | None = None) -> SelfCalibration:
    """Self-calibrate from ``frames`` (list of 2-D uint8/uint16 arrays of one size, in time order:
    the subset to use, or more, of which ``cfg.max_frames`` are chosen by ``cfg.subset``; see
    :func:`candidate_frames`); ``indices`` their frame numbers in the sequence (for the record). ``focal0``
    (px) replaces the field-of-view start; ``principal`` (cx, cy) the image centre."""
    cfg = cfg or SelfCalibConfig()
    if cfg.model not in ("RADIAL", "SIMPLE_RADIAL"):
        raise ValueError(f"self-calibration model must be RADIAL or SIMPLE_RADIAL, got {cfg.model!r}")
    if cfg.tracks not in ("weak", "always", "off"):
        raise ValueError(f"self-calibration tracks must be weak, always or off, got {cfg.tracks!r}")
    h, w = np.asarray(frames[0]).shape
    idx = list(range(len(frames))) if indices is None else [int(i) for i in indices]
    keep = [k for k, f in enumerate(frames) if float(np.asarray(f, np.float32).std()) >= cfg.min_frame_std]
    frames, idx = [frames[k] for k in keep], [idx[k] for k in keep]
    if len(frames) < 5:
        return guess(w, h, cfg.fov_deg, f"only {len(frames)} frames with content", idx)
    if cfg.subset not in ("rotation", "even"):
        raise ValueError(f"self-calibration subset must be rotation or even, got {cfg.subset!r}")
    subset_figs = {"subset": cfg.subset, "candidates": len(frames)}
    if len(frames) > cfg.max_frames:
        if cfg.subset == "rotation":
            t0 = time.perf_counter()
            path = pan_path(frames, cfg.proxy_width, mask)
            pick = rotation_subset(path, cfg.max_frames, cfg.extreme_share, cfg.extreme_gap)
            subset_figs.update({"pan_proxy_span_px": [round(float(v), 1) for v in np.ptp(path, axis=0)],
                                "subset_s": round(time.perf_counter() - t0, 2)})
        else:
            pick = select_frames(len(frames), cfg.max_frames)
        frames, idx = [frames[k] for k in pick], [idx[k] for k in pick]
    s = min(1.0, cfg.max_width / w)
    if s < 1.0:
        size = (int(round(w * s)), int(round(h * s)))
        frames = [cv2.resize(np.asarray(f), size, interpolation=cv2.INTER_AREA) for f in frames]
        if mask is not None:
            mask = cv2.resize(np.asarray(mask, np.uint8), size, interpolation=cv2.INTER_NEAREST)
        sw = size[0]
    else:
        sw = w
    cx, cy = principal if principal is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    f0 = focal0 * s if focal0 else fov_focal(sw, cfg.fov_deg)
    # the resizing rule of geometry/camera.py: x -> (x + 0.5) s - 0.5
    params = [f0, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5, 0.0] + ([0.0] if cfg.model == "RADIAL" else [])
    if cfg.features not in FEATURES + ("both",):
        raise ValueError(f"self-calibration features must be both or one of {FEATURES}, got {cfg.features!r}")
    need = max(5, int(math.ceil(cfg.min_registered * len(frames))))
    order = FEATURES if cfg.features == "both" else (cfg.features,) + tuple(k for k in FEATURES if k != cfg.features)
    runs = []
    for kind in order:
        imgs, sfm_cfg, extra = _feature_frames(frames, kind, sw, mask, cfg)
        res = run_sfm(imgs, cfg.model, params, refine=True, cfg=sfm_cfg, mask=mask)
        runs.append((kind, res, extra))
        if cfg.features != "both" and int(res.registered.sum()) >= need:
            break
    tried = {k: {"registered": int(r.registered.sum()), "focal_px": round(float(r.params[0]) / s, 2),
                 "residual_px": round(float(r.reproj_error) / s, 4)} for k, r, _ in runs}
    good = [run for run in runs if int(run[1].registered.sum()) >= need]
    kind, res, extra = min(good, key=lambda run: run[1].reproj_error) if good else \
        max(runs, key=lambda run: int(run[1].registered.sum()))
    reg = [idx[k] for k in np.flatnonzero(res.registered)]
    figs = {**res.figures, **extra, **subset_figs, "features": kind, "tried": tried, "scale": round(s, 4),
            "fov_deg": cfg.fov_deg}
    if not good:
        counts = ", ".join(f"{v['registered']} ({k} images)" for k, v in tried.items())
        g = guess(w, h, cfg.fov_deg, f"SfM registered {counts} of {len(frames)} frames (need {need})", idx)
        g.figures.update(figs)
        return g
    focal = float(res.params[0]) / s
    radial = res.radial
    model, resid = res.model, float(res.reproj_error)
    prof = focal_profile(model, resid, cfg.profile_step, cfg.min_focal_rise_pct, s) \
        if cfg.profile_step > 0 and model is not None else {}
    figs.update(prof)
    use = model is not None and (cfg.tracks == "always" or (cfg.tracks == "weak" and prof.get("focal_weak", False)))
    if use:
        rec, tfigs = refine_on_tracks(model, _feature_frames(frames, "local", sw, mask, cfg)[0], mask, cfg.track)
        figs.update(tfigs)
        if rec is not None:  # the joint adjustment of SIFT points and tracks replaces the SfM estimate
            cam = rec.cameras[sorted(rec.cameras.keys())[0]]
            figs.update({"sfm_focal_px": round(focal, 2), "sfm_residual_px": round(resid / s, 4),
                         "track_focal_px": round(float(cam.params[0]) / s, 2),
                         **{"sfm_" + k: v for k, v in prof.items()}})
            model, resid = rec, float(rec.compute_mean_reprojection_error())
            focal, radial = float(cam.params[0]) / s, [float(v) for v in cam.params[3:]]
            if cfg.profile_step > 0:
                figs.update(focal_profile(model, resid, cfg.profile_step, cfg.min_focal_rise_pct, s))
    return SelfCalibration(w, h, focal, float(cx), float(cy), radial, "sfm", resid / s, idx, reg,
                           figures={**figs, "fov_deg_estimated": round(math.degrees(2 * math.atan(0.5 * w / focal)), 2)})


def focal_profile(rec, error: float, step: float, min_rise_pct: float, scale: float = 1.0) -> dict:
    """Figures of the reprojection error with the focal length held ``step`` below and above the
    estimate of the reconstruction ``rec`` (mean reprojection error ``error`` px;
    :func:`tomgs_recon.tracking.sfm.held_focal_error`): the
    smaller rise in %, and whether it is below ``min_rise_pct`` (weakly constrained). Focal length
    is observable from rotation; a forward walk leaves it, the radial terms and the lateral scale of
    the scene nearly interchangeable (simulated corridor: the error at 5 % off within 0.01 % of the
    minimum's, the estimate itself 5 % out)."""
    t0 = time.perf_counter()
    errs = [(m, held_focal_error(rec, m)) for m in (1.0 - step, 1.0 + step)]
    rise = min(100.0 * (e / error - 1.0) for _, e in errs)
    return {"profile_step": step, "focal_profile": [[round(m, 4), round(e / scale, 4)] for m, e in errs],
            "focal_rise_pct": round(rise, 3), "focal_weak": bool(rise < min_rise_pct),
            "profile_s": round(time.perf_counter() - t0, 1)}


def _feature_frames(frames, kind: str, width: int, mask, cfg: SelfCalibConfig):
    """(frames for :func:`run_sfm`, its config, figures) for feature images of ``kind``."""
    if kind == "clahe":
        return frames, cfg.sfm, {}
    pattern, figs = estimate_fixed_pattern(frames, NUCConfig(enabled=cfg.nuc)) if cfg.nuc else (None, {})
    k = width / 320.0  # the tracking image's scales are pixels at 320 px wide
    tcfg = TrackingImageConfig()
    tcfg = replace(tcfg, mean_sigma=tcfg.mean_sigma * k, contrast_sigma=tcfg.contrast_sigma * k)
    imgs = [tracking_image(apply_fixed_pattern(np.asarray(f), pattern), tcfg, mask) for f in frames]
    # already locally normalised: CLAHE on top would only raise the noise
    return imgs, replace(cfg.sfm, clahe_clip=0.0), {"nuc": figs.get("nuc", "off")}
