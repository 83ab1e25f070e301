"""``tomgs render``: gray and depth renders of the Gaussian map.

Default: the held-out frames (every ``every``-th frame not used for mapping, the paper's
protocol) into ``WS/renders/NNNNNN.png`` (same stem as the enhanced frame) and
``WS/renders/depth/NNNNNN.npy`` (+ preview). When the map has appearance grids
(``WS/map/appearance.npz``) and ``appearance`` is on, each held-out render takes the appearance
interpolated in time from the mapping keyframes around it (no pixel of the held-out frame is used),
and the canonical render (the map alone, as the PLY shows it) goes to ``WS/renders/canonical/``;
the flythrough takes each frame's interpolated appearance too. Custom poses have no time: they
render the map alone. With ``poses`` (a TUM file or a COLMAP model folder)
the renders go to ``out`` instead (default ``WS/renders_custom/``). ``video`` adds an MP4
flythrough along the whole trajectory.

Radiometric maps (``WS/map/radiometry.json`` target ``radiometric``): each held-out render is a
radiometric image (the map's value through the camera-fixed sensor field and the frame's global
gain/offset and drift amplitude from a line in time through the nearest mapping frames,
``term_fit``) written as 16-bit counts to ``WS/renders/radiometric/NNNNNN.png``
(+ ``NNNNNN_kelvin.npy`` float32 when calibrated, + a false-colour preview with a legend in
``radiometric/preview/``). The 8-bit ``WS/renders/NNNNNN.png`` of the paper's protocol is the
enhancement (the method and options ``tomgs enhance`` ran with) applied to those counts standing in
the sequence in place of the held-out frames: its tone statistics come from the other frames and
the renders, never from a held-out frame.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from tomgs_formats import trajectory as traj_io
from tomgs_formats.appearance import read_appearance
from tomgs_formats.colmap import read_colmap_model
from tomgs_formats.depthmaps import write_depth
from tomgs_formats.frames import read_camera, read_frames
from tomgs_formats.images import write_png
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.outputs import check_output_dir, write_marker
from tomgs_formats.radiometry import read_radiometry
from tomgs_formats.workspace import RenderFolder, Workspace, atomic_dir, atomic_file, frame_stem
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera, invert_pose
from tomgs_recon.mapping.appearance import appearance_at, apply_appearance, drift_segments, interpolate_grids
from tomgs_recon.mapping.raster import rasterize, resolve
from tomgs_recon.stages.common import heldout_indices, load_splats, load_trajectory
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar


RENDER_MARKER = ".tomgs-render.json"  # marks a --out folder that tomgs render wrote


@dataclass
class RenderConfig:
    every: int = 5
    """held-out protocol: every 5th non-mapping frame (MonoGS eval)"""
    poses: str | None = None
    """TUM file or COLMAP model dir to render instead"""
    out: str | None = None
    """output folder for --poses renders (default WS/renders_custom)"""
    video: bool = False
    """MP4 flythrough along the full trajectory"""
    video_fps: float = 15.0
    """frame rate of the flythrough video"""
    overwrite: bool = False
    """--out: replace a folder that tomgs did not write (never a workspace)"""
    backend: str = "auto"
    """rasterizer backend: auto | cpu | torch | gsplat"""
    bg: float = 0.0
    """background gray"""
    appearance: bool = True
    """held-out renders with the keyframe appearance interpolated in time"""
    colormap: str = "inferno"
    """radiometric previews: gray | inferno | ironbow | magma | plasma | viridis | turbo"""
    term_fit: int = 6
    """radiometric maps: held-out terms from a robust line in time through this many nearest mapping frames (0: linear between two)"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        from tomgs_recon.mapping.radiometry import COLORMAPS
        checks.at_least("every", self.every, 0)
        checks.at_least("term_fit", self.term_fit, 0)
        checks.positive("video_fps", self.video_fps)
        checks.one_of("colormap", self.colormap, COLORMAPS)


def _u8(gray: torch.Tensor) -> np.ndarray:
    return (gray.clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


def render_views(splats: dict, T_cw: np.ndarray, cam: PinholeCamera, backend: str, bg: float,
                 grids: list[np.ndarray] | None = None, as_float: bool = False):
    """Yield (gray uint8 [H,W], depth float32 [H,W], alpha float32 [H,W], canonical gray uint8 or
    None) for each pose; with ``grids`` (one appearance grid per pose) ``gray`` has it applied;
    ``as_float`` (no grids) yields the map's value as float32 in [0, 1] instead of uint8 gray."""
    if as_float and grids is not None:
        raise ValueError("render_views: as_float renders the map's own value, without appearance grids")
    dev = splats["means"].device
    K = torch.as_tensor(cam.K, dtype=torch.float32, device=dev)
    with torch.no_grad():
        for i, T in enumerate(T_cw):
            out = rasterize(splats["means"], splats["quats"], splats["scales"], splats["opacities"],
                            splats["gray"], torch.as_tensor(T, dtype=torch.float32, device=dev), K,
                            cam.width, cam.height, backend=backend, bg=bg)
            if as_float:
                yield (out.gray.clamp(0, 1).cpu().numpy().astype(np.float32),
                       out.depth.cpu().numpy().astype(np.float32), out.alpha.cpu().numpy().astype(np.float32), None)
                continue
            canon = _u8(out.gray)
            gray = _u8(apply_appearance(out.gray, torch.as_tensor(grids[i], device=dev))) if grids is not None else canon
            yield (gray, out.depth.cpu().numpy().astype(np.float32), out.alpha.cpu().numpy().astype(np.float32),
                   canon if grids is not None else None)


def _enhance_options(ws: Workspace):
    """(method, EnhanceOptions, NUC on) that `tomgs enhance` ran with (defaults when unrecorded)."""
    from tomgs_formats.manifest import Manifest
    from tomgs_recon.stages.enhance import EnhanceConfig

    rec = Manifest(ws).stage("enhance") or {}
    params = {k: v for k, v in (rec.get("params") or {}).items() if k in EnhanceConfig.__dataclass_fields__}
    ec = EnhanceConfig(**params)
    return ec.method, ec.options()


def radiometric_heldout(ws: Workspace, splats: dict, idx: list[int], T_cw: np.ndarray, cam: PinholeCamera,
                        backend: str, bg: float, app, rad, pattern, colormap: str, tmp: Path,
                        term_fit: int = 0) -> None:
    """Write the radiometric renders of held-out frames ``idx`` and their enhanced 8-bit versions
    (per-frame terms: :func:`~tomgs_recon.mapping.appearance.terms_in_time` over ``term_fit`` mapping frames, 0 = linear between two)."""
    from tomgs_formats.radiometry import write_float_image
    from tomgs_recon.enhance.nuc import CorrectedFrames
    from tomgs_recon.enhance.pipeline import enhance_replaced
    from tomgs_recon.evaluation.plots import false_colour_preview
    from tomgs_recon.mapping.radiometry import fill_uncovered
    from tomgs_formats.frames import read_raw

    dev = splats["means"].device
    K = torch.as_tensor(cam.K, dtype=torch.float32, device=dev)
    out_dir = RenderFolder(tmp)
    out_dir.preview_dir.mkdir(parents=True)
    if app is not None:
        out_dir.canonical_dir.mkdir(exist_ok=True)
    counts: dict[int, np.ndarray] = {}
    frames = read_frames(ws)
    breaks = drift_segments([f.frozen for f in frames])
    with torch.no_grad():
        for i, T in zip(idx, T_cw):
            out = rasterize(splats["means"], splats["quats"], splats["scales"], splats["opacities"],
                            splats["gray"], torch.as_tensor(T, dtype=torch.float32, device=dev), K,
                            cam.width, cam.height, backend=backend, bg=bg)
            v = torch.as_tensor(fill_uncovered(out.gray.cpu().numpy(), out.alpha.cpu().numpy()), device=dev)
            if app is not None:
                v = appearance_at(v, i, app.frames, app.grids, app.field, app.drift, term_fit, breaks)
                write_png(out_dir.canonical(i), _u8(out.gray))
            c = rad.to_counts(v.cpu().numpy())
            counts[i] = np.clip(np.rint(c), 0, 65535).astype(np.uint16)
            write_png(out_dir.radiometric(i), counts[i])
            lab, shown = "counts (NUC-corrected)", c
            if rad.calibrated:
                shown = rad.to_kelvin(c)
                write_float_image(out_dir.kelvin(i), shown)
                lab = "temperature [K]"
            lo, hi = (rad.to_kelvin([rad.lo, rad.hi]) if rad.calibrated else (rad.lo, rad.hi))
            write_png(out_dir.preview(i),
                      false_colour_preview(shown, float(lo), float(hi), colormap, lab, f"frame {i}"))
            write_depth(out_dir.depth(i),
                        np.where(out.alpha.cpu().numpy() > 0.5, out.depth.cpu().numpy(), 0.0).astype(np.float32))
    raw = CorrectedFrames(_RawSeq(ws, frames, read_raw), pattern)
    method, opts = _enhance_options(ws)
    enh = enhance_replaced(raw, counts, method, opts, skip=[f.dropout for f in frames])
    for i, img in enh.items():
        write_png(out_dir.view(i), img)


class _RawSeq:
    def __init__(self, ws, frames, reader):
        self.ws, self.frames, self.reader = ws, frames, reader

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.reader(self.ws, self.frames[i])


def _custom_poses(ws: Workspace, path: Path) -> tuple[list[str], np.ndarray]:
    if path.is_dir():
        model = read_colmap_model(path)
        return [Path(n).stem for n in model.names], model.T_cw
    if not path.exists():
        raise InputError(f"{path}: pose file not found")
    t, T_wc = traj_io.read_tum(path)
    stems = [frame_stem(i) for i in range(len(t))]
    try:  # name by the workspace frame with the same timestamp when there is one
        frames = read_frames(ws)
        ts = np.array([f.timestamp for f in frames])
        for k, tk in enumerate(t):
            j = int(np.argmin(np.abs(ts - tk)))
            if abs(ts[j] - tk) < 1e-3:
                stems[k] = Path(frames[j].name).stem
    except FileNotFoundError:
        pass
    return stems, invert_pose(T_wc)


def _write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    h, w = frames[0].shape[:2]
    with atomic_file(path) as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h), isColor=True)
        if not vw.isOpened():
            raise OSError(f"{path}: OpenCV cannot write MP4 here")
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
        vw.release()


def run(ws: Workspace, cfg: RenderConfig, force: bool = False) -> StageResult:
    cfg.check()
    custom = Path(cfg.poses) if cfg.poses else None
    out_dir = Path(cfg.out) if cfg.out else (ws.renders_custom_dir if custom else ws.renders_dir)
    if cfg.out:  # a user-named folder: never replace what tomgs did not write
        check_output_dir(out_dir, RENDER_MARKER, cfg.overwrite)
    inputs = [ws.splats_ply, ws.trajectory_txt, ws.camera_json] + ([custom] if custom else [ws.keyframes_json])
    if cfg.appearance and not custom and ws.appearance_npz.exists():
        inputs.append(ws.appearance_npz)
    if not custom and ws.radiometry_json.exists():
        inputs += [ws.radiometry_json, ws.raw_dir] + ([ws.nuc_pattern_npy] if ws.nuc_pattern_npy.exists() else [])

    def work() -> dict:
        cam = read_camera(ws)
        backend, device = resolve(cfg.backend)
        splats = load_splats(ws, device)
        if custom:
            stems, T_cw = _custom_poses(ws, custom)
        else:
            _, T_all = load_trajectory(ws)
            idx = heldout_indices(ws, cfg.every)
            stems, T_cw = [frame_stem(i) for i in idx], T_all[idx]
        grids, app = None, None
        if cfg.appearance and not custom and ws.appearance_npz.exists():
            app = read_appearance(ws.appearance_npz)
            if (app.width, app.height) != (cam.width, cam.height):
                raise InputError(f"{ws.appearance_npz}: made for {app.width}x{app.height}, camera is "
                                 f"{cam.width}x{cam.height} (rerun `tomgs map`)")
            grids = [interpolate_grids(app.grids, app.frames, i) for i in idx]
        target, rad_doc = read_radiometry(ws.radiometry_json)
        t0 = time.perf_counter()
        if target == "radiometric" and not custom:
            from tomgs_formats.radiometry import read_float_image
            from tomgs_recon.mapping.radiometry import Radiometry

            rad = Radiometry(**rad_doc)
            pattern = read_float_image(ws.nuc_pattern_npy) if ws.nuc_pattern_npy.exists() else None
            with atomic_dir(out_dir) as tmp:
                RenderFolder(tmp).depth_dir.mkdir()
                radiometric_heldout(ws, splats, idx, T_cw, cam, backend, cfg.bg, app if cfg.appearance else None,
                                    rad, pattern, cfg.colormap, tmp, cfg.term_fit)
                if cfg.video:
                    _, T_all = load_trajectory(ws)
                    posed = [i for i in range(len(T_all)) if np.isfinite(T_all[i]).all()]
                    vid = [g for g, _, _, _ in render_views(splats, T_all[posed], cam, backend, cfg.bg, None)]
                    _write_video(RenderFolder(tmp).flythrough_mp4, vid, cfg.video_fps)
            dt = time.perf_counter() - t0
            return {"views": len(stems), "gaussians": int(splats["means"].shape[0]), "target": target,
                    "appearance": app is not None and cfg.appearance, "calibrated": rad.calibrated,
                    "ms_per_view": 1000.0 * dt / max(1, len(stems)), "out": str(out_dir)}
        with atomic_dir(out_dir) as tmp, progress_bar("render") as bar:
            dst = RenderFolder(tmp)
            dst.depth_dir.mkdir()
            if cfg.out:
                write_marker(tmp, RENDER_MARKER, {"kind": "render", "workspace": str(ws.root.resolve())})
            if grids is not None:
                dst.canonical_dir.mkdir()
            for k, (stem, (g, d, a, c)) in enumerate(zip(stems, render_views(splats, T_cw, cam, backend, cfg.bg,
                                                                                grids))):
                write_png(dst.view(stem), g)
                if c is not None:
                    write_png(dst.canonical(stem), c)
                write_depth(dst.depth(stem), np.where(a > 0.5, d, 0.0))
                bar(k + 1, len(stems), "")
            if cfg.video:
                _, T_all = load_trajectory(ws)
                posed = [i for i in range(len(T_all)) if np.isfinite(T_all[i]).all()]  # SfM may leave some out
                vg = [interpolate_grids(app.grids, app.frames, i) for i in posed] if app else None
                vid = [g for g, _, _, _ in render_views(splats, T_all[posed], cam, backend, cfg.bg, vg)]
                _write_video(dst.flythrough_mp4, vid, cfg.video_fps)
        dt = time.perf_counter() - t0
        return {"views": len(stems), "gaussians": int(splats["means"].shape[0]), "appearance": grids is not None,
                "ms_per_view": 1000.0 * dt / max(1, len(stems) + (len(T_cw) if cfg.video else 0)),
                "out": str(out_dir)}

    return run_stage(ws, "render" if not custom else "render_custom", asdict(cfg), inputs,
                     [out_dir], work, force=force)
