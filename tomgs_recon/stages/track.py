"""``tomgs track``: TIO odometry -> ``WS/tracking/``.

The tracker sees its own image (``--tracking-image local``, the default): the locally normalised
raw frames of ``WS/raw`` after the scene-based fixed-pattern removal
(:mod:`tomgs_recon.tracking.tracking_image`), the same whatever ``tomgs enhance --method`` was
used and unchanged by a global gain/offset change between frames; ``--tracking-image enhanced``
tracks on the 8-bit enhanced frames instead. The enhanced frames give the points' gray values.

Reads ``WS/raw/``, ``WS/enhanced/``, ``WS/frames.json`` (timestamps, frozen flags),
``WS/camera.json``, the optional ``WS/priors/`` (DSO layer) and ``WS/mask.png``. Writes, atomically:

* ``trajectory.txt`` -- TUM, camera-to-world, the input timestamps: every frame of the main
  component (all frames unless tracking split, see below);
* ``sparse/0/`` -- COLMAP model (PINHOLE working camera, one image per frame of the main component
  named like its enhanced file, points3D from subsampled multi-view-consistent keyframe depths);
* ``keyframes.json`` -- ``{"keyframes": [{"index", "name", "timestamp", "component",
  "consistent_fraction"}] (main component), "failures": [...], "restarts": [frame, ...]`` (frames
  where a new segment started), ``"links": [{"frame", "to_frame", "inliers", "scale", "rms"}]``
  (restarted segments relocalised against an earlier keyframe), ``"components": [{"id", "frames",
  "first", "last", "keyframes", "trajectory", "model"}]``, ``"frame_component"`` (one per frame,
  -1 = not posed), ``"other_keyframes"`` and ``"unregistered"`` (frames outside the main component:
  map, render and eval leave them out)}``;
* when segments could not be linked, ``components/N/trajectory.txt`` and ``sparse/N/`` for each
  component N >= 1, ordered by size, each with its own origin and scale (as COLMAP's several models);
* ``depth/NNNNNN.npy`` keyframe z-depth at working resolution (+ preview) and
  ``NNNNNN_valid.png`` its multi-view-consistency mask (255 = consistent).
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from tomgs_formats.colmap import write_colmap_model
from tomgs_formats.depthmaps import write_depth
from tomgs_formats.frames import read_camera, read_enhanced, read_frames, read_raw
from tomgs_formats.images import read_image, write_png
from tomgs_formats.keyframes import Keyframe, KeyframesDoc, write_keyframes
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.priors import read_prior, read_priors_meta
from tomgs_formats.trajectory import write_tum
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.tracking.frame_source import FrameSource
from tomgs_recon.tracking.sfm import MethodChoice, SfmConfig
from tomgs_recon.tracking.tio import TrackerConfig, TrackResult, camera_to_world, track_sequence
from tomgs_recon.tracking.tracking_image import TrackingImageConfig, tracking_image
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar, warn


@dataclass
class TrackConfig:
    """``tomgs track`` options; the algorithm's parameters (operator, weights, device, use_prior, ...)
    are in ``tracker``."""

    point_stride: int = 4
    """subsample keyframe depth every N pixels for points3D"""
    text: bool = False
    """COLMAP text instead of binary"""
    tracking_image: str = "local"
    """local (normalised raw counts) | enhanced (the 8-bit enhanced frames)"""
    nuc: bool = True
    """scene-based fixed-pattern removal of the raw frames (as enhance)"""
    local_image: TrackingImageConfig = field(default_factory=TrackingImageConfig)
    """the tracker's own locally normalised image of the raw counts"""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """the flow tracker (TIO: frontend, backend, DSO, filler)"""
    method: str = "auto"
    """auto (sfm for photo sets, else flow; sfm when flow loses many frames) | flow | sfm (pycolmap on the
    enhanced frames); stages/posing.py"""
    from_colmap: str | None = None
    """import poses from this COLMAP model folder instead of tracking"""
    from_tum: str | None = None
    """import poses from this TUM file (matched by timestamp)"""
    sfm: SfmConfig = field(default_factory=SfmConfig)
    """pycolmap posing (--method sfm / auto)"""
    choice: MethodChoice = field(default_factory=MethodChoice)
    """--method auto thresholds"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        from tomgs_recon.stages.posing import METHODS
        checks.one_of("tracking_image", self.tracking_image, TRACKING_IMAGES)
        checks.one_of("method", self.method, METHODS)
        checks.one_of("operator", self.tracker.operator, ("flow", "droid"))
        checks.at_least("point_stride", self.point_stride, 1)
        if self.from_colmap and self.from_tum:
            raise InputError("--from-colmap and --from-tum: give one of them")


TRACKING_IMAGES = ("local", "enhanced")


def tracking_frames(ws: Workspace, frames, cfg: TrackConfig, mask: np.ndarray | None,
                    shape: tuple[int, int]) -> FrameSource:
    """The frames the tracker sees (N, H, W) uint8, made when read: :func:`tracking_image` of
    the raw frames after the fixed-pattern removal (frozen and dead frames excluded from its
    estimate, which reads only its sampled frames)."""
    from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern

    def load_raw(i: int) -> np.ndarray:
        r = read_raw(ws, frames[i])
        if r.shape != tuple(shape):
            raise InputError(f"{ws.raw_frame(frames[i].index)}: raw frame is {r.shape[1]}x{r.shape[0]}, enhanced "
                             f"frames are {shape[1]}x{shape[0]} (rerun `tomgs enhance`)")
        return r

    first = load_raw(0)
    raw = FrameSource(len(frames), load_raw, shape, first.dtype)
    pattern, _ = estimate_fixed_pattern(raw, NUCConfig(enabled=cfg.nuc),
                                        usable=~np.array([f.no_info for f in frames]))
    return raw.map(lambda r: tracking_image(apply_fixed_pattern(r, pattern), cfg.local_image, mask), np.uint8)


def _load(ws: Workspace):
    """(frames, camera, enhanced frames as a :class:`FrameSource` (read when used), mask)."""
    if not ws.frames_json.exists():
        raise MissingArtifactError(f"{ws.frames_json}: missing (run `tomgs ingest` first)")
    if not ws.enhanced_dir.is_dir():
        raise MissingArtifactError(f"{ws.enhanced_dir}: missing (run `tomgs enhance` first)")
    frames = read_frames(ws)
    camera = read_camera(ws)
    for f in frames:     # fail before tracking, not when the frame is reached
        if not ws.enhanced_frame(f.index).exists():
            read_enhanced(ws, f.index)
    shape = read_enhanced(ws, frames[0].index).shape
    images = FrameSource(len(frames), lambda i: read_enhanced(ws, frames[i].index, shape), shape, np.uint8)
    mask = None
    if ws.mask_png.exists():
        m = read_image(ws.mask_png)
        if m.shape != images.shape[1:]:
            raise InputError(f"{ws.mask_png}: mask is {m.shape[1]}x{m.shape[0]}, frames are "
                             f"{images.shape[2]}x{images.shape[1]}")
        mask = (m > 0).astype(np.uint8)
    return frames, camera, images, mask


def _load_prior(ws: Workspace, n: int, shape) -> FrameSource | None:
    """The priors as disparity (N, H, W), read when used; None without priors or when every
    prior pixel is invalid."""
    meta = read_priors_meta(ws)
    if meta is None:
        return None
    for i in range(n):   # a missing prior fails before tracking
        if not ws.prior_frame(i).exists():
            read_prior(ws, i)
    from tomgs_recon.depth.base import to_disparity

    def load(i: int) -> np.ndarray:
        m = read_prior(ws, i)
        if m.shape != tuple(shape):
            raise InputError(f"{ws.priors_dir}: priors are {m.shape[1]}x{m.shape[0]}, frames are "
                             f"{shape[1]}x{shape[0]}")
        return to_disparity(m, meta["kind"])

    disp = FrameSource(n, load, shape, np.float32)
    if not any((np.isfinite(d) & (d > 0)).any() for d in disp):  # nothing to fuse: the DSO layer would only mislead
        logging.getLogger("tomgs").warning(f"{ws.priors_dir}: every prior pixel is invalid; "
                                           "tracking without the depth prior (DSO layer off)")
        return None
    return disp


def keyframe_points(result: TrackResult, camera, images: np.ndarray, stride: int, select=None):
    """World points + gray values from subsampled consistent keyframe depths (of the keyframes
    where ``select`` (K,) is True, default all)."""
    T_wc = camera_to_world(result.T_cw[result.keyframes])
    pts, gray = [], []
    for k, f in enumerate(result.keyframes):
        if select is not None and not select[k]:
            continue
        d = result.kf_depth[k][::stride, ::stride]
        v = result.kf_valid[k][::stride, ::stride] & (d > 0)
        if not v.any():
            continue
        P = camera.unproject(result.kf_depth[k])[::stride, ::stride][v]
        pts.append(P @ T_wc[k][:3, :3].T + T_wc[k][:3, 3])
        gray.append(images[f][::stride, ::stride][v])
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    return np.concatenate(pts), np.concatenate(gray)


def run(ws: Workspace, cfg: TrackConfig | None = None, force: bool = False) -> StageResult:
    cfg = cfg or TrackConfig()
    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    cfg.check()
    inputs = [ws.frames_json, ws.camera_json, ws.enhanced_dir]
    if cfg.tracking_image == "local":
        inputs.append(ws.raw_dir)
    if ws.priors_dir.exists():
        inputs.append(ws.priors_dir)
    if ws.mask_png.exists():
        inputs.append(ws.mask_png)
    inputs += [p for p in (cfg.from_colmap, cfg.from_tum) if p]
    outputs = [ws.trajectory_txt, ws.sparse_dir, ws.keyframes_json, ws.tracking_depth_dir]

    def work() -> dict:  # --method / --from-* dispatch; flow_work is the flow tracker
        from tomgs_recon.stages.posing import track_with_method
        return track_with_method(ws, cfg, flow_work)

    def flow_work() -> dict:
        frames, camera, images, mask = _load(ws)
        prior = _load_prior(ws, len(frames), images.shape[1:]) if cfg.tracker.use_prior else None
        ts = np.array([f.timestamp for f in frames])
        frozen = np.array([f.no_info for f in frames])  # frozen or dropout: interpolated only
        with progress_bar("track") as bar:
            seen = images if cfg.tracking_image == "enhanced" else \
                tracking_frames(ws, frames, cfg, mask, images.shape[1:])
            res = track_sequence(seen, camera, ts, frozen, prior, mask, cfg.tracker,
                                 progress=lambda ph, i, n: bar(i, n, ph))
        names = [f"{frame_stem(f.index)}.png" for f in frames]
        n = len(frames)
        fcomp = np.zeros(n, np.int64) if res.frame_component is None else res.frame_component
        kcomp = np.zeros(len(res.keyframes), np.int64) if res.kf_component is None else res.kf_component
        n_comp = int(kcomp.max()) + 1 if len(kcomp) else 1
        xyz, gray = keyframe_points(res, camera, images, max(1, cfg.point_stride), kcomp == 0)
        comps = []
        with atomic_dir(ws.tracking_dir) as tmp:
            # one trajectory + COLMAP model per component (own origin and scale, as COLMAP's
            # sparse/N); trajectory.txt and sparse/0 hold the main one
            for c in range(n_comp):
                sel = np.flatnonzero(fcomp == c)
                traj = tmp / ws.component_trajectory(c).relative_to(ws.tracking_dir)
                traj.parent.mkdir(parents=True, exist_ok=True)
                write_tum(traj, ts[sel], camera_to_world(res.T_cw[sel]))
                pts = (xyz, gray) if c == 0 else keyframe_points(res, camera, images, max(1, cfg.point_stride),
                                                                 kcomp == c)
                write_colmap_model(tmp / ws.sparse_model_dir(c).relative_to(ws.tracking_dir), camera,
                                   [names[i] for i in sel], res.T_cw[sel], *pts, text=cfg.text)
                comps.append({"id": c, "frames": int(len(sel)), "first": int(sel[0]), "last": int(sel[-1]),
                              "keyframes": [int(f) for f in res.keyframes[kcomp == c]],
                              "trajectory": ws.component_trajectory(c).relative_to(ws.tracking_dir).as_posix(),
                              "model": ws.sparse_model_dir(c).relative_to(ws.tracking_dir).as_posix()})
            ddir = tmp / ws.tracking_depth_dir.name
            ddir.mkdir()
            kfs, others = [], []
            for k, f in enumerate(res.keyframes.tolist()):
                write_depth(ws.tracking_depth(f, ddir), res.kf_depth[k])
                write_png(ws.tracking_valid(f, ddir), (res.kf_valid[k] * 255).astype(np.uint8))
                (kfs if kcomp[k] == 0 else others).append(
                    Keyframe(int(f), names[f], float(ts[f]), float(res.kf_valid[k].mean()), int(kcomp[k])))
            write_keyframes(tmp / ws.keyframes_json.name, KeyframesDoc(
                kfs, list(res.failures), list(res.figures.get("restarts", [])),
                [int(i) for i in np.flatnonzero(fcomp != 0)], camera.to_dict(),
                links=list(res.figures.get("links", [])), components=comps, frame_component=list(fcomp),
                other_keyframes=others))
        figs = dict(res.figures)
        figs["points3D"] = int(len(xyz))
        if res.failures:
            for a, b, r in res.failures:
                warn(f"track: tracking failure in frames {a}-{b}: {r} (poses there are interpolated)")
            for ln in res.figures.get("links", []):
                warn(f"track: the segment restarted before frame {ln['frame']} was relocalised against "
                     f"keyframe {ln['to_frame']} ({ln['inliers']} PnP inliers) and optimised with the earlier frames")
        if n_comp > 1:
            warn(f"track: the sequence splits into {n_comp} components that could not be linked; "
                 f"trajectory.txt and sparse/0 hold the main one ({comps[0]['frames']} of {n} frames), the others "
                 "are in " + ", ".join(c["trajectory"] for c in comps[1:]) + " (each with its own origin and "
                 f"scale); {int((fcomp < 0).sum())} frames between them are not posed")
        return figs

    return run_stage(ws, "track", asdict(cfg), inputs=inputs, outputs=outputs, work=work, force=force)
