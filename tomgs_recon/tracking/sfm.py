"""Structure from motion for image sets (photo surveys, sparse or fast video) with pycolmap.

``run_sfm(images, camera, cfg)`` poses a sequence of 2-D frames: SIFT features on CLAHE-equalised
8-bit images, exhaustive matching for small sets (every pair; vocabulary-free loop closure) or
sequential matching with quadratic overlap for larger ones, then COLMAP's incremental mapper.
Intrinsics are held fixed (a calibrated, undistorted PINHOLE camera) or refined (self-calibration:
``SIMPLE_RADIAL``/``RADIAL``, principal point fixed at the given value). The largest model is kept;
frames it does not register are reported as such, never posed by guesswork.

pycolmap's mapping pipeline reads its database and images from files, so the frames pass through a
private temporary folder that is removed on return; nothing else touches the file system.

Conventions (geometry/camera.py): ``T_cw`` world-to-camera; pixel centres at integer coordinates
(COLMAP's +0.5 is applied on the way in and removed on the way out).
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tomgs_recon.errors import InputError

COLMAP_PIXEL_SHIFT = 0.5
CAMERA_MODELS = ("PINHOLE", "SIMPLE_RADIAL", "RADIAL")


@dataclass
class SfmConfig:
    """pycolmap SfM parameters (COLMAP defaults unless stated)."""

    max_features: int = 4096
    """SIFT features per image (COLMAP 8192; half keeps 2-core matching ~3x faster)"""
    exhaustive_max: int = 80
    """sets up to this many frames: all pairs are matched"""
    sequential_overlap: int = 12
    """larger sets: each frame against the next 12 (+ quadratic overlap)"""
    clahe_clip: float = 2.0
    """CLAHE clip limit of the feature images (thermal frames are low-contrast)"""
    clahe_tiles: int = 8
    """CLAHE tile grid"""
    init_min_num_inliers: int = 50
    """two-view initialisation inliers (COLMAP 100; thermal frames give fewer)"""
    init_min_tri_angle: float = 4.0
    """deg, two-view initialisation parallax (COLMAP 16: simulated walks with frames 0.5-1 s apart then
    found no initial pair in 5 of 12 runs; 4 found one in all but 2)"""
    abs_pose_min_num_inliers: int = 20
    """registration inliers (COLMAP 30)"""
    min_model_size: int = 3
    """smaller models are discarded (COLMAP 10; short sets need fewer)"""
    min_frame_points: int = 10
    """a registered frame observing fewer model points is left out (its pose rests on nothing)"""
    seed: int = 0
    """RANSAC / mapper seed"""
    threads: int = -1
    """pycolmap threads (-1 = all cores)"""


@dataclass
class SfmResult:
    """Poses and structure of the largest model; unregistered frames have NaN poses."""

    T_cw: np.ndarray
    """(N, 4, 4) world-to-camera, NaN where not registered"""
    registered: np.ndarray
    """(N,) bool"""
    camera_model: str
    """COLMAP model name of the (refined) camera"""
    params: np.ndarray
    """its parameters, OpenCV pixel convention (cx, cy without +0.5)"""
    points_xyz: np.ndarray
    """(M, 3) world points"""
    points_gray: np.ndarray
    """(M,) uint8 gray from the feature images"""
    observations: list = field(default_factory=list)
    """per frame (uv [k,2] px, point index [k]) or None"""
    reproj_error: float = float("nan")
    """mean reprojection error (px)"""
    figures: dict = field(default_factory=dict)
    model: object = None
    """the pycolmap Reconstruction itself (in memory; for held_focal_error)"""

    @property
    def focal(self) -> float:
        return float(self.params[0]) if self.camera_model != "PINHOLE" else float(np.mean(self.params[:2]))

    @property
    def radial(self) -> list[float]:
        """Radial coefficients (k1[, k2]) of the camera; empty for PINHOLE."""
        return [float(v) for v in self.params[3:]] if self.camera_model != "PINHOLE" else []


def feature_image(img: np.ndarray, clip: float = 2.0, tiles: int = 8) -> np.ndarray:
    """8-bit CLAHE image for feature extraction from an 8- or 16-bit frame (16-bit: 0.5/99.5 %
    percentile stretch first, so a few hot pixels do not flatten the scene)."""
    a = np.asarray(img)
    if a.ndim != 2:
        raise ValueError(f"feature_image: expected a 2-D frame, got shape {a.shape}")
    if a.dtype != np.uint8:
        f = a.astype(np.float32)
        lo, hi = np.percentile(f, (0.5, 99.5))
        a = np.clip((f - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)
    if clip > 0:
        a = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(a)
    return a


def _pycolmap():
    import pycolmap  # heavy import, kept local

    pycolmap.logging.minloglevel = 2  # warnings and errors only: the mapper's INFO log is thousands of lines
    return pycolmap


def bundle_adjust(rec, refine_focal: bool) -> None:
    """Global bundle adjustment of ``rec`` in place: poses, points and radial terms, the focal length
    if ``refine_focal``; principal point fixed; two poses fix the gauge. The adjuster itself
    rather than ``pycolmap.bundle_adjustment``, which logs at INFO whatever the log level."""
    pycolmap = _pycolmap()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_focal_length = refine_focal
    opts.refine_extra_params = True
    opts.refine_principal_point = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()


def _params_string(model: str, params) -> str:
    p = [float(v) for v in params]
    p[1 if model != "PINHOLE" else 2] += COLMAP_PIXEL_SHIFT
    p[2 if model != "PINHOLE" else 3] += COLMAP_PIXEL_SHIFT
    return ",".join(repr(v) for v in p)


def _from_colmap_params(model: str, params) -> np.ndarray:
    p = np.asarray(params, dtype=np.float64).copy()
    i, j = (1, 2) if model != "PINHOLE" else (2, 3)
    p[i] -= COLMAP_PIXEL_SHIFT
    p[j] -= COLMAP_PIXEL_SHIFT
    return p


def _start(images, cfg: SfmConfig, who: str, what: str):
    """``(pycolmap, start time, feature images, database names)`` for at least 2 ``images``."""
    n = len(images)
    if n < 2:
        raise InputError(f"{who}: need at least 2 {what}, got {n}")
    pycolmap = _pycolmap()
    t0 = time.perf_counter()
    feats = [feature_image(im, cfg.clahe_clip, cfg.clahe_tiles) for im in images]
    return pycolmap, t0, feats, [f"{i:06d}.png" for i in range(n)]


def run_sfm(images, camera_model: str, params, refine: bool, cfg: SfmConfig | None = None,
            mask: np.ndarray | None = None) -> SfmResult:
    """Incremental SfM of ``images`` (N 2-D uint8/uint16 frames of one size).

    ``camera_model`` in :data:`CAMERA_MODELS` with ``params`` in OpenCV pixel convention
    (PINHOLE fx fy cx cy; SIMPLE_RADIAL f cx cy k1; RADIAL f cx cy k1 k2). ``refine`` refines focal
    length and radial terms (self-calibration); otherwise the intrinsics stay fixed. The principal
    point is never refined (a single sequence rarely constrains it). ``mask`` (H, W; 0 = ignore)
    excludes pixels from feature extraction.
    """
    cfg = cfg or SfmConfig()
    if camera_model not in CAMERA_MODELS:
        raise InputError(f"sfm: camera model {camera_model!r} not in {CAMERA_MODELS}")
    pycolmap, t0, feats, names = _start(images, cfg, "sfm", "frames")
    n = len(names)
    with tempfile.TemporaryDirectory(prefix="tomgs-sfm-") as tmp:
        root = Path(tmp)
        db, img_dir, figures = _features_and_matches(root, feats, names, camera_model, params, cfg, mask)
        t_match = time.perf_counter()
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cfg.threads
        opts.random_seed = cfg.seed
        opts.min_model_size = min(cfg.min_model_size, n)
        opts.extract_colors = False
        opts.ba_refine_focal_length = refine
        opts.ba_refine_extra_params = refine
        opts.ba_refine_principal_point = False
        opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
        opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
        opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
        opts.mapper.abs_pose_refine_focal_length = refine
        opts.mapper.abs_pose_refine_extra_params = refine
        out_dir = root / "sparse"
        out_dir.mkdir()
        recs = pycolmap.incremental_mapping(db, img_dir, out_dir, options=opts)
        t_map = time.perf_counter()
    figures = {**figures, "frames": n, "models": len(recs), "mapping_s": round(t_map - t_match, 1),
               "total_s": round(t_map - t0, 1)}
    if not recs:
        nan = np.full((n, 4, 4), np.nan)
        return SfmResult(nan, np.zeros(n, bool), camera_model, np.asarray(params, np.float64),
                         np.zeros((0, 3)), np.zeros(0, np.uint8), [None] * n, figures=figures)
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    res = _result(rec, names, feats, camera_model, figures)
    res.model = rec
    return res


def held_focal_error(rec, multiple: float) -> float:
    """Mean reprojection error (px) of a copy of the reconstruction ``rec`` bundle-adjusted with its
    focal length held at ``multiple`` times its own (poses, points and radial terms free, principal
    point fixed): how much the data resist that focal length. Under forward motion focal length,
    radial terms and the scene's lateral scale are nearly interchangeable, and the rise is then
    near zero."""
    pycolmap = _pycolmap()
    copy = pycolmap.Reconstruction(rec)
    for cam in copy.cameras.values():
        p = [float(v) for v in cam.params]
        for i in cam.focal_length_idxs():
            p[i] *= multiple
        cam.params = p
    bundle_adjust(copy, refine_focal=False)
    copy.update_point_3d_errors()
    return float(copy.compute_mean_reprojection_error())


def _features_and_matches(root: Path, feats, names, camera_model, params, cfg: SfmConfig, mask):
    """SIFT features and verified matches of the feature images into ``root/database.db``."""
    pycolmap = _pycolmap()
    pycolmap.set_random_seed(cfg.seed)
    t0 = time.perf_counter()
    h, w = feats[0].shape
    img_dir = root / "images"
    img_dir.mkdir()
    for name, f in zip(names, feats):
        if f.shape != (h, w):
            raise InputError(f"sfm: frame {name} is {f.shape[1]}x{f.shape[0]}, the first is {w}x{h}")
        cv2.imwrite(str(img_dir / name), f)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = _params_string(camera_model, params)
    if mask is not None:
        cv2.imwrite(str(root / "mask.png"), np.where(np.asarray(mask) > 0, 255, 0).astype(np.uint8))
        reader.camera_mask_path = str(root / "mask.png")
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = cfg.max_features
    ext.num_threads = cfg.threads
    db = root / "database.db"
    pycolmap.extract_features(db, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    t_feat = time.perf_counter()
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = cfg.threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.seed
    if len(names) <= cfg.exhaustive_max:
        pycolmap.match_exhaustive(db, matching_options=match, verification_options=verify,
                                  device=pycolmap.Device.cpu)
        matching = "exhaustive"
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.sequential_overlap
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(db, matching_options=match, pairing_options=pairing,
                                  verification_options=verify, device=pycolmap.Device.cpu)
        matching = f"sequential (overlap {cfg.sequential_overlap}, quadratic)"
    figs = {"matching": matching, "features_s": round(t_feat - t0, 1),
            "matching_s": round(time.perf_counter() - t_feat, 1)}
    return db, img_dir, figs


def triangulate(images, pinhole, T_cw: np.ndarray, cfg: SfmConfig | None = None,
                mask: np.ndarray | None = None) -> SfmResult:
    """Points triangulated from feature matches of ``images`` with known poses ``T_cw`` [N,4,4] and a
    fixed PINHOLE camera ``pinhole`` (fx, fy, cx, cy; OpenCV convention): COLMAP's point triangulator
    (poses and intrinsics are not changed)."""
    cfg = cfg or SfmConfig()
    pycolmap, t0, feats, names = _start(images, cfg, "triangulate", "posed frames")
    h, w = feats[0].shape
    with tempfile.TemporaryDirectory(prefix="tomgs-tri-") as tmp:
        root = Path(tmp)
        db, img_dir, figures = _features_and_matches(root, feats, names, "PINHOLE", pinhole, cfg, mask)
        with pycolmap.Database.open(db) as d:
            db_images = d.read_all_images()
        rec = pycolmap.Reconstruction()
        p = _params_string("PINHOLE", pinhole).split(",")
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=w, height=h,
                                                        params=[float(v) for v in p]))
        index = {nm: i for i, nm in enumerate(names)}
        for im in db_images:
            Ti = np.asarray(T_cw[index[im.name]], np.float64)
            img = pycolmap.Image(name=im.name, keypoints=np.zeros((0, 2)), camera_id=1, image_id=im.image_id)
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(Ti[:3, :4])))
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cfg.threads
        opts.random_seed = cfg.seed
        opts.extract_colors = False
        out = root / "sparse"
        out.mkdir()
        rec = pycolmap.triangulate_points(rec, db, img_dir, out, options=opts, refine_intrinsics=False)
    figures = {**figures, "frames": len(names), "total_s": round(time.perf_counter() - t0, 1)}
    return _result(rec, names, feats, "PINHOLE", figures)


def _result(rec, names, feats, camera_model, figures) -> SfmResult:
    n = len(names)
    index = {nm: i for i, nm in enumerate(names)}
    T = np.full((n, 4, 4), np.nan)
    reg = np.zeros(n, bool)
    pid = {p: k for k, p in enumerate(sorted(rec.points3D.keys()))}
    xyz = np.zeros((len(pid), 3))
    err = np.zeros(len(pid))
    for p, k in pid.items():
        xyz[k] = rec.points3D[p].xyz
        err[k] = rec.points3D[p].error
    gray = np.zeros(len(pid), np.float64)
    cnt = np.zeros(len(pid), np.int64)
    obs: list = [None] * n
    for im in rec.images.values():
        i = index.get(im.name)
        if i is None or not im.has_pose:
            continue
        reg[i] = True
        T[i] = np.eye(4)
        T[i, :3, :4] = im.cam_from_world().matrix()
        uv, ids = [], []
        for p2 in im.points2D:
            if p2.has_point3D():
                uv.append(np.asarray(p2.xy) - COLMAP_PIXEL_SHIFT)
                ids.append(pid[p2.point3D_id])
        if uv:
            uv_a, ids_a = np.array(uv), np.array(ids)
            obs[i] = (uv_a, ids_a)
            h, w = feats[i].shape
            u = np.clip(np.round(uv_a[:, 0]).astype(int), 0, w - 1)
            v = np.clip(np.round(uv_a[:, 1]).astype(int), 0, h - 1)
            np.add.at(gray, ids_a, feats[i][v, u])
            np.add.at(cnt, ids_a, 1)
    cam = rec.cameras[sorted(rec.cameras.keys())[0]]
    params = _from_colmap_params(camera_model, cam.params)
    figures = {**figures, "registered": int(reg.sum()), "points3D": int(len(xyz)),
               "reproj_error_px": round(float(rec.compute_mean_reprojection_error()), 3)}
    return SfmResult(T, reg, camera_model, params, xyz,
                     np.round(gray / np.maximum(cnt, 1)).astype(np.uint8), obs,
                     float(rec.compute_mean_reprojection_error()), figures)


def sparse_depth(T_cw: np.ndarray, points_xyz: np.ndarray, uv: np.ndarray, ids: np.ndarray, width: int,
                 height: int, max_gap_px: float = 24.0) -> tuple[np.ndarray, np.ndarray]:
    """Dense z-depth and validity of one frame from its observed sparse points.

    Inverse depth is interpolated linearly over the Delaunay triangulation of the observations and
    kept only within ``max_gap_px`` of an observation (elsewhere 0 / invalid): the mapper spawns
    Gaussians and takes its depth loss only where the depth is supported by points nearby.
    """
    from scipy.interpolate import LinearNDInterpolator

    depth = np.zeros((height, width), np.float32)
    valid = np.zeros((height, width), bool)
    if uv is None or len(uv) < 3:
        return depth, valid
    P = points_xyz[ids] @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = P[:, 2]
    ok = (z > 1e-6) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= height - 0.5)
    uv, z = uv[ok], z[ok]
    if len(z) < 3:
        return depth, valid
    near = np.full((height, width), 255, np.uint8)
    near[np.clip(np.round(uv[:, 1]).astype(int), 0, height - 1), np.clip(np.round(uv[:, 0]).astype(int), 0, width - 1)] = 0
    dist = cv2.distanceTransform(near, cv2.DIST_L2, 3)
    try:
        interp = LinearNDInterpolator(uv, 1.0 / z, fill_value=0.0)
    except Exception:  # degenerate (collinear) point sets have no triangulation
        return depth, valid
    # the interpolant is evaluated at the centres of step x step blocks and resized, which puts each
    # sample back at its own position (per-pixel evaluation took 0.7 s a frame at 320x256); inverse
    # depth varies slowly between the sparse points
    step = 4
    gy, gx = np.mgrid[0:height:step, 0:width:step].astype(np.float64) + (step - 1) / 2.0
    coarse = interp(gx.ravel(), gy.ravel()).reshape(gx.shape).astype(np.float32)
    size = (gx.shape[1] * step, gx.shape[0] * step)
    disp = cv2.resize(coarse, size, interpolation=cv2.INTER_LINEAR)[:height, :width]
    zero = cv2.resize((coarse <= 0).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)[:height, :width] > 0
    valid = (disp > 0) & ~zero & (dist <= max_gap_px)
    depth[valid] = (1.0 / disp[valid]).astype(np.float32)
    return depth, valid


def frame_motion(images, max_pairs: int = 30, max_corners: int = 300) -> dict:
    """How far apart consecutive frames are, from sparse Lucas-Kanade tracks (forward-backward checked).

    Returns ``median_px`` (median displacement of the tracked corners over the sampled pairs, as a
    fraction of the image width in ``median_frac``) and ``tracked`` (median fraction of corners
    that survive the check; low when frames barely overlap).
    """
    n = len(images)
    if n < 2:
        return {"median_px": 0.0, "median_frac": 0.0, "tracked": 1.0, "pairs": 0}
    step = max(1, (n - 1) // max_pairs)
    disp, tracked = [], []
    width = np.asarray(images[0]).shape[1]
    for i in range(0, n - 1, step):
        a, b = feature_image(images[i]), feature_image(images[i + 1])
        p0 = cv2.goodFeaturesToTrack(a, max_corners, 0.01, 7)
        if p0 is None or len(p0) < 8:
            tracked.append(0.0)
            continue
        lk = dict(winSize=(21, 21), maxLevel=4, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, s1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, **lk)
        p0r, s2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **lk)
        good = (s1.ravel() == 1) & (s2.ravel() == 1) & (np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1) < 1.0)
        tracked.append(float(good.mean()))
        if good.sum() >= 8:
            disp.append(float(np.median(np.linalg.norm((p1 - p0).reshape(-1, 2)[good], axis=1))))
    med = float(np.median(disp)) if disp else float("inf")
    return {"median_px": round(med, 2), "median_frac": round(med / width, 4) if np.isfinite(med) else float("inf"),
            "tracked": round(float(np.median(tracked)), 3), "pairs": len(tracked)}


@dataclass
class MethodChoice:
    """Thresholds of ``--method auto`` (project values; DUNR photo survey: 4.6-6 s, ~20 % of the
    width between frames; 30 fps video: 0.03 s, < 2 %)."""

    max_video_dt: float = 0.5
    """s: median frame interval above this -> photo set (sfm)"""
    max_motion_frac: float = 0.08
    """median displacement above this fraction of the width -> sfm"""
    min_tracked: float = 0.5
    """fewer LK tracks surviving than this -> frames barely overlap -> sfm"""
    fallback_lost_fraction: float = 0.1
    """flow tracker lost more than this share -> retry with sfm"""


def choose_method(timestamps: np.ndarray, images, cfg: MethodChoice | None = None) -> tuple[str, str]:
    """(``"sfm"`` | ``"flow"``, reason) for ``--method auto`` from frame spacing in time and image motion."""
    cfg = cfg or MethodChoice()
    ts = np.asarray(timestamps, np.float64)
    dt = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
    if dt > cfg.max_video_dt:
        return "sfm", f"frames are {dt:.2g} s apart (median; video is < {cfg.max_video_dt} s)"
    m = frame_motion(images)
    if m["tracked"] < cfg.min_tracked:
        return "sfm", f"only {100 * m['tracked']:.0f} % of corners track between consecutive frames"
    if m["median_frac"] > cfg.max_motion_frac:
        return "sfm", (f"consecutive frames move {m['median_px']:.0f} px ({100 * m['median_frac']:.0f} % of the "
                       f"width, median)")
    return "flow", (f"video-like: {dt:.2g} s and {m['median_px']:.1f} px between frames (median)")
