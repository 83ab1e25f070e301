"""Workspace layout: the one place that names every artifact path of a tomgs workspace.

A workspace ``WS`` is a folder that the stages read from and write to::

    WS/frames.json            frame list (index, name, timestamp [s], source, flags)
    WS/camera.json            working-resolution pinhole camera + original calibration
    WS/raw/NNNNNN.png         undistorted, resized frames (16-bit, or 8-bit if the input was)
    WS/mask.png               optional static mask (0 = ignore, non-zero = use)
    WS/manifest.json          per-stage record (parameters, fingerprints, times, status, figures)
    WS/enhanced/NNNNNN.png    8-bit enhanced frames                       (enhance)
    WS/priors/NNNNNN.npy      monocular depth priors + meta.json          (depth)
    WS/tracking/              trajectory.txt, sparse/0/, keyframes.json, depth/   (track)
    WS/proxy_depth/           proxy depth per keyframe                    (map)
    WS/map/splats.ply         the Gaussian map (standard 3DGS PLY)        (map)
    WS/map/frames.json        mapping views; train_log.json, loss_curve.png, checkpoint.npz
    WS/map/submaps/NN/        one submap (`tomgs map --submaps`): checkpoint.npz, result.npz
    WS/renders/               held-out renders (+ depth/)                 (render)
    WS/eval/metrics.json      metrics                                     (eval)
    WS/mesh/mesh.ply          TSDF mesh                                   (mesh)

Every artifact is written through :func:`atomic_file` / :func:`atomic_dir`, so an interrupted stage
never leaves a file or folder under its final name.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

FRAME_NAME_DIGITS = 6
FINGERPRINT_CACHE = ".tomgs-fingerprints.json"


def frame_stem(index: int) -> str:
    """File stem of frame ``index`` in every per-frame folder (``000042``)."""
    return f"{index:0{FRAME_NAME_DIGITS}d}"


def _stem(view: int | str) -> str:
    return frame_stem(view) if isinstance(view, (int, np.integer)) else str(view)


@dataclass(frozen=True)
class RenderFolder:
    """Layout of a render folder (``WS/renders``, ``WS/renders_custom`` or ``tomgs render --out DIR``,
    or the temporary folder that becomes one). Views are frame indices or file stems."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def view(self, view: int | str) -> Path:
        """The 8-bit render (``NNNNNN.png``)."""
        return self.root / f"{_stem(view)}.png"

    @property
    def canonical_dir(self) -> Path:
        """The map alone, without the per-frame appearance."""
        return self.root / "canonical"

    def canonical(self, view: int | str) -> Path:
        return self.canonical_dir / f"{_stem(view)}.png"

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    def depth(self, view: int | str) -> Path:
        return self.depth_dir / f"{_stem(view)}.npy"

    @property
    def radiometric_dir(self) -> Path:
        """Radiometric renders: 16-bit counts, ``_kelvin.npy`` when calibrated, ``preview/``."""
        return self.root / "radiometric"

    def radiometric(self, view: int | str) -> Path:
        return self.radiometric_dir / f"{_stem(view)}.png"

    def kelvin(self, view: int | str) -> Path:
        return self.radiometric_dir / f"{_stem(view)}_kelvin.npy"

    @property
    def preview_dir(self) -> Path:
        return self.radiometric_dir / "preview"

    def preview(self, view: int | str) -> Path:
        return self.preview_dir / f"{_stem(view)}.png"

    @property
    def flythrough_mp4(self) -> Path:
        return self.root / "flythrough.mp4"


@dataclass(frozen=True)
class EvalFolder:
    """Layout of ``WS/eval`` (or the temporary folder that becomes it)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def metrics_json(self) -> Path:
        return self.root / "metrics.json"

    @property
    def metrics_md(self) -> Path:
        return self.root / "metrics.md"

    @property
    def per_frame_csv(self) -> Path:
        """Per held-out view: psnr, ssim, ... (one row per render)."""
        return self.root / "per_frame.csv"

    @property
    def contact_sheet_png(self) -> Path:
        return self.root / "contact_sheet.png"

    @property
    def ate_per_frame_csv(self) -> Path:
        return self.root / "ate_per_frame.csv"

    @property
    def trajectory_top_png(self) -> Path:
        return self.root / "trajectory_top.png"

    @property
    def ate_over_time_png(self) -> Path:
        return self.root / "ate_over_time.png"


@dataclass(frozen=True)
class Workspace:
    """Paths of one workspace. Pure path arithmetic: nothing is created on construction."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # --- ingest ---------------------------------------------------------------------------
    @property
    def frames_json(self) -> Path:
        return self.root / "frames.json"

    @property
    def camera_json(self) -> Path:
        return self.root / "camera.json"

    @property
    def raw_dir(self) -> Path:
        return self.root / "raw"

    @property
    def mask_png(self) -> Path:
        return self.root / "mask.png"

    @property
    def manifest_json(self) -> Path:
        return self.root / "manifest.json"

    @property
    def fingerprint_cache_json(self) -> Path:
        """Content fingerprints of the inputs, keyed by size, mtime and inode (``tomgs_formats.manifest``)."""
        return self.root / FINGERPRINT_CACHE

    @property
    def gt_trajectory(self) -> Path:
        """Ground truth copied in by ingest/simulate when the input carries one (TUM)."""
        return self.root / "groundtruth.txt"

    # --- enhance --------------------------------------------------------------------------
    @property
    def enhanced_dir(self) -> Path:
        return self.root / "enhanced"

    @property
    def enhance_report_json(self) -> Path:
        return self.enhanced_dir / "report.json"

    @property
    def enhance_report_sheet_png(self) -> Path:
        """The report's contact sheet (in a subfolder, so ``enhanced/*.png`` are frames only)."""
        return self.enhanced_dir / "report" / "contact_sheet.png"

    # --- depth ----------------------------------------------------------------------------
    @property
    def priors_dir(self) -> Path:
        return self.root / "priors"

    @property
    def priors_meta_json(self) -> Path:
        return self.priors_dir / "meta.json"

    # --- track ----------------------------------------------------------------------------
    @property
    def tracking_dir(self) -> Path:
        return self.root / "tracking"

    @property
    def trajectory_txt(self) -> Path:
        return self.tracking_dir / "trajectory.txt"

    @property
    def sparse_dir(self) -> Path:
        return self.tracking_dir / "sparse" / "0"

    @property
    def keyframes_json(self) -> Path:
        return self.tracking_dir / "keyframes.json"

    def sparse_model_dir(self, component: int) -> Path:
        """COLMAP model of tracking component ``component`` (0 = the main one, ``sparse_dir``)."""
        return self.tracking_dir / "sparse" / str(int(component))

    def component_trajectory(self, component: int) -> Path:
        """TUM trajectory of tracking component ``component``; 0 is ``trajectory.txt`` itself."""
        if int(component) == 0:
            return self.trajectory_txt
        return self.tracking_dir / "components" / str(int(component)) / "trajectory.txt"

    @property
    def tracking_depth_dir(self) -> Path:
        return self.tracking_dir / "depth"

    def tracking_depth(self, index: int, folder: Path | None = None) -> Path:
        """Keyframe ``index``'s z-depth (``.npy``) in ``tracking/depth/`` (or ``folder``, a temporary one)."""
        return Path(folder or self.tracking_depth_dir) / f"{frame_stem(index)}.npy"

    def tracking_valid(self, index: int, folder: Path | None = None) -> Path:
        """Keyframe ``index``'s multi-view-consistency mask (PNG, 255 = consistent)."""
        return Path(folder or self.tracking_depth_dir) / f"{frame_stem(index)}_valid.png"

    # --- map ------------------------------------------------------------------------------
    @property
    def proxy_depth_dir(self) -> Path:
        return self.root / "proxy_depth"

    @property
    def proxy_depth_meta_json(self) -> Path:
        """The per-keyframe prior fits of the proxy depth (``tomgs_formats.mapdocs``)."""
        return self.proxy_depth_dir / "meta.json"

    def proxy_depth(self, index: int, folder: Path | None = None) -> Path:
        """Keyframe ``index``'s proxy depth (``.npy``) in ``proxy_depth/`` (or ``folder``)."""
        return Path(folder or self.proxy_depth_dir) / f"{frame_stem(index)}.npy"

    def proxy_valid(self, index: int, folder: Path | None = None) -> Path:
        return Path(folder or self.proxy_depth_dir) / f"{frame_stem(index)}_valid.png"

    @property
    def map_dir(self) -> Path:
        return self.root / "map"

    @property
    def splats_ply(self) -> Path:
        return self.map_dir / "splats.ply"

    @property
    def map_checkpoint(self) -> Path:
        """Resumable mapper state (``tomgs_formats.checkpoint``: npz + JSON, never a pickle)."""
        return self.map_dir / "checkpoint.npz"

    @property
    def submaps_dir(self) -> Path:
        """The submaps of ``tomgs map --submaps`` (one folder each, merged into ``splats.ply``)."""
        return self.map_dir / "submaps"

    def submap_dir(self, index: int) -> Path:
        return self.submaps_dir / f"{int(index):02d}"

    def submap_checkpoint(self, index: int) -> Path:
        """Resumable mapper state of submap ``index`` while it maps (same format as ``map_checkpoint``)."""
        return self.submap_dir(index) / "checkpoint.npz"

    def submap_result(self, index: int) -> Path:
        """The finished submap (``tomgs_formats.submaps``): a rerun with the same key reuses it."""
        return self.submap_dir(index) / "result.npz"

    @property
    def appearance_npz(self) -> Path:
        return self.map_dir / "appearance.npz"

    @property
    def radiometry_json(self) -> Path:
        """The map's radiometric normalisation and calibration (``tomgs_formats.radiometry``)."""
        return self.map_dir / "radiometry.json"

    @property
    def nuc_pattern_npy(self) -> Path:
        """The fixed-pattern estimate the radiometric map was trained with (float32 counts)."""
        return self.map_dir / "nuc_pattern.npy"

    @property
    def renders_radiometric_dir(self) -> Path:
        return self.renders.radiometric_dir

    @property
    def map_frames_json(self) -> Path:
        """The frames the mapper trained on (``tomgs_formats.mapdocs``)."""
        return self.map_dir / "frames.json"

    @property
    def train_log_json(self) -> Path:
        return self.map_dir / "train_log.json"

    @property
    def loss_curve_png(self) -> Path:
        return self.map_dir / "loss_curve.png"

    # --- render / eval / mesh -------------------------------------------------------------
    @property
    def renders_dir(self) -> Path:
        return self.root / "renders"

    @property
    def renders(self) -> RenderFolder:
        return RenderFolder(self.renders_dir)

    @property
    def renders_custom_dir(self) -> Path:
        """Renders at poses from a file (``tomgs render --poses``)."""
        return self.root / "renders_custom"

    @property
    def renders_depth_dir(self) -> Path:
        return self.renders.depth_dir

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def eval(self) -> EvalFolder:
        return EvalFolder(self.eval_dir)

    @property
    def metrics_json(self) -> Path:
        return self.eval.metrics_json

    @property
    def mesh_dir(self) -> Path:
        return self.root / "mesh"

    @property
    def mesh_ply(self) -> Path:
        return self.mesh_dir / "mesh.ply"

    @property
    def mesh_poisson_ply(self) -> Path:
        """Screened-Poisson surface from the Gaussian centres (``tomgs mesh --poisson``)."""
        return self.mesh_dir / "mesh_poisson.ply"

    # --- per-frame helpers ----------------------------------------------------------------
    def raw_frame(self, index: int) -> Path:
        return self.raw_dir / f"{frame_stem(index)}.png"

    def enhanced_frame(self, index: int) -> Path:
        return self.enhanced_dir / f"{frame_stem(index)}.png"

    def prior_frame(self, index: int, folder: Path | None = None) -> Path:
        """Frame ``index``'s depth prior in ``priors/`` (or ``folder``, a temporary one)."""
        return Path(folder or self.priors_dir) / f"{frame_stem(index)}.npy"


# ------------------------------------------------------------------------------------------
# Atomic writes
# ------------------------------------------------------------------------------------------
def _tmp_sibling(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{kind}-{uuid.uuid4().hex[:8]}.tmp")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary name keeps the final suffix (``.x.png.tmp`` would confuse OpenCV), so writers
    that infer the format from the extension work unchanged.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex[:8]}-{path.name}")
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"atomic write of {path} produced no file")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary folder; on success it replaces ``path`` (old content removed).

    A killed process leaves only a hidden ``.name.dir-XXXX.tmp`` folder, never ``path`` itself
    half-written. Leftover temporary folders are removed by :func:`clean_stale_tmp`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path, "dir")
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if path.exists():
            old = _tmp_sibling(path, "old")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def clean_stale_tmp(folder: str | os.PathLike) -> int:
    """Remove temporary files/folders left by killed runs directly inside ``folder``."""
    folder = Path(folder)
    n = 0
    if not folder.is_dir():
        return 0
    for p in folder.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp") or p.name.startswith(".tmp-"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
    return n


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def scratch_dir(prefix: str = "tomgs-") -> Path:
    return Path(tempfile.mkdtemp(prefix=prefix))
