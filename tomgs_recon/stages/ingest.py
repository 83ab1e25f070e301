"""``tomgs ingest INPUT WS``: raw frames (image folder, bag, video file or multi-page TIFF) ->
``WS/raw``, ``frames.json``, ``camera.json`` (+ ``mask.png``, ``groundtruth.txt``).

``--frames A:B`` / ``--stride N`` pick input frames by index (every input form); the picked
frames keep their own timestamps. Dead frames (all-zero, constant, saturated:
:mod:`tomgs_recon.enhance.dropout`) are written like the others and flagged ``dropout`` in
``frames.json``; fewer than 2 usable frames is an input error.

Without a calibration file the camera is self-calibrated from a strided subset of the frames
(``stages/calibrate.self_calibrate_input``: focal length and radial distortion by SfM, or the
``fov_deg`` guess when that fails), recorded in ``camera.json`` under ``original.self_calibration``.

Per frame: check size / bit depth / timestamp order, undistort to a pinhole camera of the input
size (``formats.calibration.build_undistorter``: alpha=0 / balance=0, every output pixel valid),
resize to the working resolution (INTER_AREA when shrinking, linear otherwise), keep 16- or
8-bit. ``raw/`` is written inside ``atomic_dir``; ``frames.json`` and ``camera.json`` only after
every frame is written, and stale ones are removed first, so an interrupted or failed ingest never
leaves a workspace that looks ingested.
"""
from __future__ import annotations

import itertools
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from tomgs_formats import trajectory as traj_io
from tomgs_formats.bags import find_bag
from tomgs_formats.calibration import Calibration, build_undistorter, find_calibration, read_calibration
from tomgs_formats.frames import FLAG_DROPOUT, FrameRecord, write_camera, write_frames
from tomgs_formats.imagefolder import ImageFolderSequence, find_image_folder, open_input, parse_selection
from tomgs_formats.images import read_image, write_png
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.outputs import check_workspace_root
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.enhance.dropout import dropout_reason
from tomgs_recon.errors import InputError
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar, warn

GT_NAMES = ("groundtruth.txt", "groundtruth.csv", "gt.txt", "poses_thermal.txt")  # + RRXIO *_gt.csv


@dataclass
class IngestConfig:
    input: str
    """raw input: image/sequence folder, bag, video file or multi-page TIFF"""
    calib: str | None = None
    """calibration file; default: one found in INPUT (calib.yaml, ...)"""
    topic: str | None = None
    """bag image topic; default: RRXIO thermal topic or the only image topic"""
    resize: str = "auto"
    """working resolution: auto (the paper's 320x256, or the largest size within it of the input's aspect
    ratio) | WxH | native"""
    mask: str | None = None
    """static mask image of the input size (0 = ignore)"""
    fps: float | None = None
    """frame rate when the input has no timestamps; default a nominal 30 Hz (warned)"""
    frames: str | None = None
    """'A:B': input frames A (inclusive) to B (exclusive), either side optional"""
    stride: int = 1
    """keep every N-th of those frames (the kept frames keep their own times)"""
    gt: str | None = None
    """ground truth (TUM, KITTI or EuRoC CSV); default: INPUT/groundtruth.txt, VIVID poses_thermal.txt or
    RRXIO <seq>_gt.csv when present"""
    gt_format: str = "auto"
    """auto | tum | kitti | euroc"""
    self_calibrate: bool = True
    """no calibration file: estimate focal + radial distortion from the frames"""
    fov_deg: float = 45.0
    """no calibration file: horizontal field-of-view guess (self-calibration's start; used as the camera
    when self-calibration fails or is off)"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.at_least("stride", self.stride, 1)
        checks.positive("fps", self.fps, allow_none=True)
        checks.one_of("gt_format", self.gt_format, ("auto", "tum", "kitti", "euroc"))
        checks.within("fov_deg", self.fov_deg, 1.0, 179.0)


AUTO_SIZE = (320, 256)   # the paper's working resolution (TOM-GS, 640x512 inputs halved)


def parse_resize(spec: str | None, native: tuple[int, int]) -> tuple[int, int]:
    """(W, H) from ``"WxH"``; ``native``/``none``/``0`` keep the input size; ``auto`` scales the input to
    the largest size within :data:`AUTO_SIZE` of its aspect ratio, in multiples of 8 (the tracker's grid
    cell): 640x512 -> 320x256, 640x480 and 160x120 -> 320x240, 1920x1080 -> 320x176. Smaller sensors are
    enlarged too: the tracker's 1/8 grid then has enough cells (a 160x120 walk tracked at 320x240 gives
    about a third of the ATE of 160x120 native; bench/RESULTS.md "Small sensors")."""
    s = (spec or "").strip().lower()
    if s in ("", "native", "none", "0", "orig", "original"):
        return native
    if s == "auto":
        f = min(AUTO_SIZE[0] / native[0], AUTO_SIZE[1] / native[1])
        return tuple(max(8, min(a, 8 * round(n * f / 8))) for n, a in zip(native, AUTO_SIZE))
    parts = s.replace("*", "x").split("x")
    try:
        w, h = int(parts[0]), int(parts[1])
        if len(parts) != 2 or w <= 0 or h <= 0:
            raise ValueError
    except (ValueError, IndexError):
        raise InputError(f"--resize: expected auto, native or WxH such as 320x256, got {spec!r}") from None
    return w, h


def _input_dirs(inp: Path) -> list[Path]:
    """Folders where a calibration / ground truth beside the input is looked for."""
    base = inp if inp.is_dir() else inp.parent
    dirs = [base]
    if (base / "metadata.yaml").is_file():  # a ROS2 bag folder: calibration usually sits beside it
        dirs.append(base.parent)
    img = find_image_folder(base) if base.is_dir() else None
    if img is not None:
        p = img
        while p != base and p not in dirs:
            dirs.append(p)
            p = p.parent
    return dirs


def resolve_calibration(cfg: IngestConfig) -> tuple[Path | None, Calibration | None]:
    """The calibration file and its contents; (None, None) when INPUT has none (self-calibration)."""
    if cfg.calib:
        p = Path(cfg.calib)
        return p, read_calibration(p)
    for d in _input_dirs(Path(cfg.input)):
        p = find_calibration(d)
        if p is not None:
            return p, read_calibration(p)
    return None, None


def resolve_groundtruth(cfg: IngestConfig) -> Path | None:
    if cfg.gt:
        p = Path(cfg.gt)
        if not p.is_file():
            raise InputError(f"{p}: ground-truth file not found")
        return p
    for d in _input_dirs(Path(cfg.input)):
        for name in GT_NAMES:
            if (d / name).is_file():
                return d / name
        csv = sorted(d.glob("*_gt.csv"))  # RRXIO: <sequence>_gt.csv beside the bag
        if len(csv) == 1:
            return csv[0]
    return None


def _warn(msg: str, notes: list[str]) -> None:
    notes.append(msg)
    warn(msg)


def _resize(img: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    h, w = img.shape[:2]
    if (w, h) == tuple(size):
        return img
    if nearest:
        interp = cv2.INTER_NEAREST
    elif size[0] <= w and size[1] <= h:
        interp = cv2.INTER_AREA
    else:
        interp = cv2.INTER_LINEAR
    return cv2.resize(img, tuple(size), interpolation=interp)


def _clear(ws: Workspace) -> None:
    """Remove ingest artifacts of an earlier run (``frames.json``, the completion marker, first),
    so an interruption while writing the new set leaves no half-matching one."""
    for p in (ws.frames_json, ws.camera_json, ws.mask_png, ws.gt_trajectory):
        p.unlink(missing_ok=True)


def _check_frame(i, t, src, img, first, prev_t, where):
    """Size / bit depth against the first frame, and strictly increasing time (InputError otherwise)."""
    f_shape, f_dtype, f_src = first
    if img.shape != f_shape:
        raise InputError(f"{src}: frame is {img.shape[1]}x{img.shape[0]}, earlier frames ({f_src}) are "
                         f"{f_shape[1]}x{f_shape[0]} (mixed image sizes)")
    if img.dtype != f_dtype:
        raise InputError(f"{src}: frame is {img.dtype}, earlier frames are {f_dtype} (mixed bit depths)")
    if not np.isfinite(t):
        raise InputError(f"{where}: timestamp {float(t)!r} at frame {i} ({src}) is not finite")
    if prev_t is not None and not t > prev_t:
        kind = "duplicate" if t == prev_t else "non-monotonic"
        raise InputError(f"{where}: {kind} timestamp {float(t)!r} at frame {i} ({src}), previous {float(prev_t)!r}")


def _check_dropout(records: list[FrameRecord], dead: list[tuple[int, str, str]], where: str,
                   notes: list[str]) -> None:
    """Warn about dead frames; :class:`InputError` when fewer than 2 usable frames remain."""
    if dead:
        shown = ", ".join(f"{i} ({why})" for i, _, why in dead[:8]) + (" ..." if len(dead) > 8 else "")
        _warn(f"{where}: {len(dead)} dead frame(s) flagged dropout (not enhanced, tracked or mapped; "
              f"posed by interpolation): {shown}", notes)
    usable = len(records) - len(dead)
    if usable < 2:
        raise InputError(f"{where}: only {usable} usable frame(s) of {len(records)} ({len(dead)} dead: "
                         f"all-zero, constant or saturated); at least 2 are needed")


def ingest(ws: Workspace, cfg: IngestConfig, seq, calib_path: Path | None, cal: Calibration | None,
           gt_path: Path | None) -> dict:
    """The work of the stage (``seq`` opened by :func:`run`; ``cal`` None: self-calibrate first)."""
    t0 = time.perf_counter()
    notes: list[str] = []
    selfcal = None
    if cal is None:  # no calibration file: estimate one from the frames (stages/calibrate.py)
        from tomgs_recon.stages.calibrate import calibration_record, self_calibrate_input
        cal, selfcal = self_calibrate_input(seq, cfg.fov_deg, run_sfm=cfg.self_calibrate)
        calib_path = Path("self-calibration")
        if not selfcal.ok:
            _warn(f"{seq.where}: no calibration file; using a {cfg.fov_deg:g} deg field-of-view guess "
                  f"(f={selfcal.focal:.1f} px, no distortion): {selfcal.reason}", notes)
        elif selfcal.weak_focal:
            _warn(f"{seq.where}: {selfcal.summary()}: little rotation in the frames used; give a calibration "
                  f"file (--calib) where the focal length matters", notes)
    for note in getattr(seq, "notes", []):
        _warn(note, notes)
    gt = traj_io.read_groundtruth(gt_path, cfg.gt_format) if gt_path is not None else None
    frames = iter(seq.iter_frames())
    head = next(frames, None)
    if head is None:
        raise InputError(f"{seq.where}: no frames")
    _, first_src, first_img = head
    fh, fw = first_img.shape
    if not cal.has_size:
        cal = cal.with_size(fw, fh)
        notes.append(f"{calib_path}: no image size in the calibration, using the frames' {fw}x{fh}")
    if (fh, fw) != (cal.height, cal.width):
        raise InputError(f"{calib_path}: calibration is {cal.width}x{cal.height} but frame "
                         f"{first_src} is {fw}x{fh}")
    if first_img.dtype == np.uint8:
        _warn(f"{seq.where}: 8-bit frames: radiometry is lost (display gray levels, often stretched per "
              f"frame by the camera's AGC, not raw sensor counts); accepted as is, 14/16-bit raw is better", notes)
    und = build_undistorter(cal)
    work_size = parse_resize(cfg.resize, (cal.width, cal.height))
    tol = 0.03 if (cfg.resize or "").strip().lower() == "auto" else 0.01   # auto rounds to multiples of 8
    if abs(work_size[0] / work_size[1] - cal.width / cal.height) > tol * cal.width / cal.height:
        _warn(f"--resize {work_size[0]}x{work_size[1]} changes the aspect ratio of the "
              f"{cal.width}x{cal.height} input (fx and fy scale differently)", notes)
    cam = und.camera.resized(*work_size)

    mask = None
    if cfg.mask:
        m = read_image(cfg.mask)
        if m.shape != (cal.height, cal.width):
            raise InputError(f"{cfg.mask}: mask is {m.shape[1]}x{m.shape[0]}, frames are {cal.width}x{cal.height}")
        mask = np.where(_resize(und.apply(m, nearest=True), work_size, nearest=True) > 0, 255, 0).astype(np.uint8)

    records: list[FrameRecord] = []
    dead: list[tuple[int, str, str]] = []   # (frame, source, reason) of dead frames
    first = (first_img.shape, first_img.dtype, first_src)
    t_gt = T_wc = None
    with atomic_dir(ws.raw_dir) as tmp, progress_bar("ingest") as bar:
        for i, (t, src, img) in enumerate(itertools.chain([head], frames)):
            _check_frame(i, t, src, img, first, records[-1].timestamp if records else None, seq.where)
            name = f"{frame_stem(i)}.png"
            write_png(Path(tmp) / name, _resize(und.apply(img), work_size))
            why = dropout_reason(img)
            if why is not None:
                dead.append((i, src, why))
            records.append(FrameRecord(i, name, float(t), src, [FLAG_DROPOUT] if why else []))
            bar(i + 1, len(seq), "")
        _check_dropout(records, dead, seq.where, notes)
        if gt is not None:
            t_gt, T_wc = gt
            if t_gt is None:  # KITTI: index-aligned with the frames
                if len(T_wc) != len(records):
                    raise InputError(f"{gt_path}: {len(T_wc)} KITTI poses for {len(records)} frames")
                t_gt = np.array([r.timestamp for r in records])
        # Everything is validated: only now drop the earlier run's artifacts (frames.json first,
        # whose absence marks an unfinished ingest), then commit raw/ and write the rest. A run
        # that fails above leaves the earlier, complete ingest untouched.
        _clear(ws)
    if mask is not None:
        write_png(ws.mask_png, mask)
    n_gt = 0
    if T_wc is not None:
        traj_io.write_tum(ws.gt_trajectory, t_gt, T_wc)
        n_gt = len(T_wc)
    original = {**cal.to_dict(), "source": str(calib_path),
                **({"self_calibration": calibration_record(selfcal)} if selfcal is not None else {}),
                "undistorted": und.camera.to_dict(),
                "undistortion": ("none" if und.map1 is None else
                                 "cv2.fisheye balance=0" if cal.distortion_model == "equidistant"
                                 else "cv2.getOptimalNewCameraMatrix alpha=0 (isotropic)")}
    write_camera(ws, cam, original)
    write_frames(ws, records)  # last: its presence marks a finished ingest

    ts = np.array([r.timestamp for r in records])
    dt = time.perf_counter() - t0
    figs = {
        "frames": len(records), "input": seq.kind, "source": seq.where,
        "input_size": f"{cal.width}x{cal.height}", "size": f"{work_size[0]}x{work_size[1]}",
        "bits": 16 if first_img.dtype == np.uint16 else 8, "undistorted": und.map1 is not None,
        "duration_s": round(float(ts[-1] - ts[0]), 3),
        "fps": round(float((len(ts) - 1) / (ts[-1] - ts[0])), 2) if len(ts) > 1 else 0.0,
        "mask": mask is not None, "gt_poses": n_gt, "ms_per_frame": round(1000 * dt / len(records), 2),
        "times": getattr(seq, "time_source", "message stamps"), "dropout": len(dead),
    }
    if selfcal is not None:
        figs["calibration"] = selfcal.summary()
        figs["self_calibrated"] = selfcal.ok
    if notes:
        figs["warnings"] = notes
    return figs


def run(ws: Workspace, cfg: IngestConfig, force: bool = False) -> StageResult:
    cfg.check()
    inp = Path(cfg.input)
    if not inp.exists():
        raise InputError(f"{inp}: input not found")
    select = parse_selection(cfg.frames, cfg.stride)
    seq = open_input(inp, topic=cfg.topic, fps=cfg.fps, select=select)
    if len(seq) < 2:
        picked = "" if select.is_all else f" selected by {select.describe()}"
        raise InputError(f"{seq.where}: {len(seq)} frame(s){picked}; at least 2 are needed")
    calib_path, cal = resolve_calibration(cfg)
    gt_path = resolve_groundtruth(cfg)
    if isinstance(seq, ImageFolderSequence):
        inputs = [seq.path] + ([Path(seq.time_source)] if Path(seq.time_source).is_file() else [])
    else:
        inputs = [find_bag(inp) or inp]
    inputs += ([calib_path] if calib_path else []) + ([Path(cfg.mask)] if cfg.mask else []) + ([gt_path] if gt_path else [])
    outputs = [ws.frames_json, ws.camera_json, ws.raw_dir] + ([ws.mask_png] if cfg.mask else []) + \
        ([ws.gt_trajectory] if gt_path else [])
    inputs = [Path(p).resolve() for p in inputs]   # the same files by any spelling of their paths
    params = {**asdict(cfg), **{k: str(Path(v).resolve()) for k in ("input", "calib", "mask", "gt")
                                if (v := getattr(cfg, k)) is not None},
              "resolved_calib": str(Path(calib_path).resolve()) if calib_path else "self-calibration",
              "resolved_gt": str(Path(gt_path).resolve()) if gt_path else None,
              "topic_used": getattr(seq, "topic", None)}
    check_workspace_root(ws.root)  # never write into a folder that tomgs did not make
    return run_stage(ws, "ingest", params, inputs=inputs, outputs=outputs,
                     work=lambda: ingest(ws, cfg, seq, calib_path, cal, gt_path), force=force)
