"""``tomgs map WS``: proxy depth (eq. 12–13) and a Gaussian map trained with the tracked poses fixed.

Reads ``WS/frames.json``, ``WS/camera.json``, ``WS/enhanced/``, ``WS/tracking/`` (keyframes.json,
trajectory.txt — or sparse/0 when the TUM file is absent — and depth/NNNNNN.npy +
NNNNNN_valid.png) and, when present, ``WS/priors/`` (meta.json ``kind`` depth | disparity).

Writes ``WS/proxy_depth/`` (NNNNNN.npy + .png preview + NNNNNN_valid.png + meta.json, in one
``atomic_dir``), and in ``WS/map/``: ``splats.ply`` (standard 3DGS layout), ``checkpoint.npz``
(periodic; a killed run resumes from it when parameters and inputs are unchanged),
``train_log.json``, ``loss_curve.png``, ``appearance.npz`` (per-keyframe appearance grids, when
``mapper.appearance.enabled``; ``tomgs render`` interpolates them in time for held-out frames) and
``frames.json`` (``{"frames": [...], "support": [...]}``: the frame indices the mapper trained on —
tracker keyframes minus the redundant ones it dropped, plus the support views — which the
render/eval stages use to pick held-out frames: every 5th frame not in this list).

Target (``target``, default enhanced; ``radiometric``, or ``auto`` for 16-bit input): the map fits the raw counts after the
fixed-pattern removal (``WS/map/nuc_pattern.npy``, estimated without the held-out frames), every
frame through one linear normalisation fitted on the mapping views (``WS/map/radiometry.json``,
with the optional kelvin calibration), with per-frame global gain/offset terms and the camera-fixed
sensor field (:func:`radiometric_mapper_config`); the PLY then carries ``counts`` (and ``kelvin``)
as extra vertex properties. 8-bit input maps the enhanced frames.

Held out (``holdout_every``, default 5): every 5th frame is never a mapping view, neither as a
tracker keyframe nor as a support view, so render/eval always have test views to score whatever
the keyframe rule (a photo set where every frame is a keyframe included). Frames without a pose
(``keyframes.json["unregistered"]``, SfM) are never used either.

Submaps (``submaps.count``, ``--submaps auto|N``, default 1 = one map): the keyframes are split
into overlapping chunks along the trajectory, each mapped on its own (resumable, in
``WS/map/submaps/NN/``) and merged into the one ``splats.ply`` (:mod:`tomgs_recon.stages.map_submaps`).

Support views (``support_gap``, default 4): where tracker keyframes are more than 4 frames apart,
tracked non-keyframes in between join the mapping as photometric-only views (their tracked pose,
no proxy depth, no spawning; :func:`tomgs_recon.mapping.keyframes.support_frames`). Lost,
frozen and dropout (dead) frames are never used.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tomgs_formats.appearance import AppearanceGrids, write_appearance
from tomgs_formats.checkpoint import load_checkpoint, save_checkpoint
from tomgs_formats.depthmaps import read_depth, write_depth
from tomgs_formats.frames import read_camera, read_enhanced, read_frames, read_raw
from tomgs_formats.images import read_image, write_png
from tomgs_formats.keyframes import read_keyframes
from tomgs_formats.mapdocs import MapFrames, TrainLog, write_map_frames, write_proxy_depth_meta, write_train_log
from tomgs_formats.manifest import (FingerprintCache, StageResult, fingerprint_path,
                                   run_stage, stage_fingerprint)
from tomgs_formats.priors import read_priors_meta
from tomgs_formats.radiometry import write_float_image, write_radiometry
from tomgs_formats.splat_ply import write_splat_ply
from tomgs_formats.submaps import remove_submaps
from tomgs_formats.workspace import Workspace, atomic_dir, clean_stale_tmp
from tomgs_recon.errors import InputError, MissingArtifactError, TomgsError, TrackingFailure
from tomgs_recon.evaluation import plots
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.mapping.appearance import AppearanceConfig
from tomgs_recon.mapping.mapper import MapConfig, train_map
from tomgs_recon.mapping.keyframes import support_frames
from tomgs_recon.mapping.proxy_depth import ProxyDepthConfig, proxy_depth
from tomgs_recon.mapping.submaps import SubmapConfig, sample_points, submap_count
from tomgs_recon.enhance.nuc import CorrectedFrames, NUCConfig, estimate_fixed_pattern
from tomgs_recon.mapping.radiometry import fit_normalisation, two_point_calibration
from tomgs_recon.mapping.strategy import STRATEGIES
from tomgs_recon.stages.common import HELDOUT_EVERY, is_heldout
from tomgs_recon.stages.progress import progress_bar
from tomgs_recon.stages import checks
from tomgs_recon.stages import map_submaps

CHECKPOINT_VERSION = 2  # npz + JSON layout (tomgs_formats.checkpoint)
_log = logging.getLogger("tomgs")


@dataclass
class MapStageConfig:
    """``tomgs map`` options (mapper defaults documented in :class:`MapConfig`)."""

    use_prior: bool = True
    """fill high-error pixels with the aligned prior (eq. 13)"""
    support_gap: int = 4
    """support views: tracked non-keyframes added so that mapping views are at most this many frames apart
    (photometric only; mapping/keyframes.support_frames; 0 = off)"""
    holdout_every: int = HELDOUT_EVERY
    """every N-th frame never trains the map: the held-out views that render/eval score
    (stages/common.is_heldout; 0 = train on every keyframe)"""
    target: str = "enhanced"
    """what the map fits: enhanced (the 8-bit frames; best on the paper's protocol, bench/RESULTS.md) |
    radiometric (the NUC-corrected counts in one sequence-wide normalisation: a PLY right on its own;
    14/16-bit input only) | auto (radiometric when 16-bit)"""
    sensor_field_px: int = 32
    """radiometric: cells of one camera-fixed gain/offset field shared by all frames (housing offset and
    shading the high-pass NUC leaves; 0 = none)"""
    nuc: bool = True
    """radiometric: remove the fixed pattern (as `tomgs enhance`), estimated without the held-out frames"""
    kelvin_per_count: float | None = None
    """linear temperature calibration (e.g. FLIR TLinear 0.01 K/count)"""
    kelvin_offset: float = 0.0
    """... kelvin at 0 counts"""
    two_point: tuple[float, float, float, float] | None = None
    """(counts_a, kelvin_a, counts_b, kelvin_b): calibration from two surfaces of known temperature
    (replaces kelvin_per_count / offset)"""
    progress: bool = True
    """show a progress bar"""
    ray: bool = False
    """--ray: map the submaps as parallel Ray tasks (local, or RAY_ADDRESS / ray_address)"""
    ray_address: str | None = None
    """--ray-address: a Ray cluster to join (with ray)"""
    mapper: MapConfig = field(default_factory=MapConfig)
    """the mapper (mapping/map_config.py)"""
    proxy: ProxyDepthConfig = field(default_factory=ProxyDepthConfig)
    """proxy depth (eqs. 12-13)"""
    submaps: SubmapConfig = field(default_factory=SubmapConfig)
    """--submaps auto|N (1 = one map)"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("target", self.target, ("auto", "radiometric", "enhanced"))
        checks.at_least("support_gap", self.support_gap, 0)
        checks.at_least("holdout_every", self.holdout_every, 0)
        checks.at_least("--sensor-field", self.sensor_field_px, 0)
        checks.positive("kelvin_per_count", self.kelvin_per_count, allow_none=True)
        checks.one_of("--appearance", self.mapper.appearance.model, ("global", "grid"))
        checks.at_least("--coarse", self.mapper.coarse_factor, 1)
        checks.one_of("--strategy", self.mapper.densification, STRATEGIES)
        try:
            self.submaps.check()
        except ValueError as e:
            raise InputError(str(e)) from None


def radiometric_mapper_config(mc: MapConfig, sensor_field_px: int = 32, prior_weight: float = 0.01) -> MapConfig:
    """The mapper configuration for a radiometric target: per-frame global gain/offset (not a spatial
    grid per frame; the gain held near 1 by a 100x identity prior) and, unless one was set, the
    camera-fixed sensor field. The identity prior's weight drops to ``prior_weight`` when it is at
    its default: a microbolometer drifts by ~0.1 of the normalised range over a few seconds, and
    at weight 1 the prior costs as much as the data term, so the offsets stop following the drift
    and the map absorbs it (240-frame bench: psnr 27.2 -> 29.9 dB, MAE 4.1 -> 2.7 counts with 0.01;
    bench/RESULTS.md)."""
    import copy

    mc = copy.deepcopy(mc)
    mc.appearance.model = "global"
    mc.appearance.gain_weight = max(mc.appearance.gain_weight, 100.0)
    if mc.appearance.weight == AppearanceConfig().weight:
        mc.appearance.weight = float(prior_weight)
    if mc.appearance.sensor_field_px == 0:
        mc.appearance.sensor_field_px = int(sensor_field_px)
    return mc


class _RawFrames:
    """Lazy indexable view of the workspace's raw frames."""

    def __init__(self, ws: Workspace, frames):
        self.ws, self.frames = ws, frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        return read_raw(self.ws, self.frames[i])


class _Indexed:
    """``frames[idx[i]]`` as an indexable, read on access."""

    def __init__(self, frames, idx: list[int]):
        self.frames, self.idx = frames, idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.frames[self.idx[i]]


def calibration(cfg: "MapStageConfig") -> tuple[float | None, float]:
    """(kelvin_per_count, kelvin_offset) from the stage options (two-point first)."""
    if cfg.two_point is not None:
        try:
            return two_point_calibration(*cfg.two_point)
        except ValueError as e:
            raise InputError(f"--two-point {cfg.two_point}: {e}") from e
    return cfg.kelvin_per_count, float(cfg.kelvin_offset)


def radiometric_frames(ws: Workspace, frames, cfg: "MapStageConfig", usable: np.ndarray):
    """(NUC-corrected raw frames as an indexable, pattern or None, figures): the pattern is
    estimated from ``usable`` frames only (never the held-out ones)."""
    raw = _RawFrames(ws, frames)
    pattern, figs = estimate_fixed_pattern(raw, NUCConfig(enabled=cfg.nuc), usable=usable)
    return CorrectedFrames(raw, pattern), pattern, figs


def _read_valid(path: Path, shape: tuple[int, int]) -> np.ndarray:
    if not path.exists():
        return np.ones(shape, bool)
    m = read_image(path)
    if m.shape != shape:
        raise InputError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, depth is {shape[1]}x{shape[0]}")
    return m > 127


def _frame_poses(ws: Workspace, frames) -> np.ndarray:
    """T_cw [N,4,4] for every frame, from trajectory.txt (TUM) or sparse/0 (COLMAP)."""
    n = len(frames)
    if ws.trajectory_txt.exists():
        from tomgs_formats.trajectory import read_tum
        t, T_wc = read_tum(ws.trajectory_txt)
        if len(t) == n:
            return invert_pose(T_wc)
        ts = np.array([f.timestamp for f in frames])
        j = np.abs(t[None, :] - ts[:, None]).argmin(axis=1)
        ok = np.abs(t[j] - ts) < 1e-3
        if not ok.any():
            raise InputError(f"{ws.trajectory_txt}: {len(t)} poses do not match the {n} frames' timestamps")
        out = np.full((n, 4, 4), np.nan)  # frames without a pose (unregistered): NaN, never used
        out[ok] = invert_pose(T_wc[j[ok]])
        return out
    if ws.sparse_dir.exists():
        from tomgs_formats.colmap import read_colmap_model
        m = read_colmap_model(ws.sparse_dir)
        by_name = {nm: T for nm, T in zip(m.names, m.T_cw)}
        out = np.tile(np.eye(4), (n, 1, 1))
        for i, f in enumerate(frames):
            if f.name in by_name:
                out[i] = by_name[f.name]
        return out
    raise MissingArtifactError(f"{ws.trajectory_txt}: missing (run `tomgs track` first)")


def _keyframes(ws: Workspace) -> tuple[list[int], list[int]]:
    """(tracker keyframe indices, frames the tracker lost) from keyframes.json."""
    doc = read_keyframes(ws)
    if not doc.keyframes:
        raise InputError(f"{ws.keyframes_json}: no keyframes")
    return doc.indices, doc.lost_frames()


def _prior_kind(ws: Workspace) -> str | None:
    meta = read_priors_meta(ws)
    return None if meta is None else meta["kind"]


def _loss_curve_png(path: Path, log: dict) -> None:
    it = np.asarray(log["iter"])
    ph = np.asarray(log["phase"])
    start = float(it[np.argmax(ph == "final")]) if (ph == "final").any() else None
    curves = {lab: log[key] for key, lab in (("loss", "total (eq. 11)"), ("l1", "gray L1"), ("depth_l1", "depth L1"))}
    write_png(path, plots.loss_curve(it, curves, f"mapping loss ({log.get('gaussians', 0)} Gaussians)",
                                     marker=start, marker_label="refinement"))


@dataclass
class _Outcome:
    """What the mapping produced, single map or merged submaps, in the shape the writers take."""

    arrays: dict
    """PLY arrays (GaussianModel.to_ply_arrays)"""
    n_gaussians: int
    used: list[int]
    """frame indices of the kept mapping views"""
    dropped: list[int]
    support_used: list[int]
    log: dict
    """train log (JSON-able)"""
    appearance: np.ndarray | None
    """[len(used), 2, gh, gw]"""
    cell_px: int = 0
    field: np.ndarray | None = None
    drift: np.ndarray | None = None
    """[len(used)]"""


def _map_single(ws: Workspace, cfg: MapStageConfig, kfs, support, T_all, cam, mapper_cfg: MapConfig, key: str,
                load_view, pixel_mask, force: bool) -> _Outcome:
    """One map over every mapping view (read when the mapper asks: ``load_view(k)`` for frame k's
    target, ``WS/proxy_depth/`` for the keyframes), resumable through ``map/checkpoint.npz``."""
    resume = None
    ck = ws.map_checkpoint
    if ck.exists() and not force:
        try:
            state = load_checkpoint(ck)
            if isinstance(state, dict) and state.get("version") == CHECKPOINT_VERSION \
                    and state.get("key") == key:
                resume = state["mapper"]
        except InputError as e:  # a corrupt or foreign checkpoint is not used; mapping starts afresh
            _log.warning(f"{e}; mapping starts from the beginning")
            resume = None
    elif ck.exists():
        ck.unlink()

    def save_ck(st: dict) -> None:
        save_checkpoint(ck, {"version": CHECKPOINT_VERSION, "key": key, "mapper": st})

    # mapping views in time order: tracker keyframes + support views (no depth)
    views = sorted(kfs + support)
    is_kf = set(kfs)
    flags = [k not in is_kf for k in views]
    source = map_submaps.workspace_views(ws, views, flags, (cam.height, cam.width), load_view)
    with progress_bar("map", cfg.progress) as bar:
        model, log = train_map(source, T_all[views], None, None, cam, mapper_cfg, progress=bar,
                               resume_state=resume, checkpoint_cb=save_ck, pixel_mask=pixel_mask,
                               support=np.array(flags))
    used = [views[i] for i in log["keyframes_used"]]
    app = log.pop("appearance")
    field_grid, drift = log.pop("sensor_field", None), log.pop("sensor_drift", None)
    kept = log["keyframes_used"]
    return _Outcome(model.to_ply_arrays(), len(model), used, [views[i] for i in log["keyframes_dropped"]],
                    [views[i] for i in log["support_used"]], log, None if app is None else app[kept],
                    log["appearance_cell_px"], field_grid, None if drift is None else drift[kept])


def _run_submap_tasks(tasks: list, cfg: MapStageConfig) -> list[dict]:
    """Each submap's result: one after the other here, or as parallel Ray tasks with ``cfg.ray``
    (:func:`~tomgs_recon.stages.distributed.run_tasks`; a failed submap stops the stage, its
    finished siblings stay reusable in ``map/submaps/``)."""
    if not cfg.ray or len(tasks) < 2:
        return [map_submaps.map_submap(t) for t in tasks]
    from dataclasses import replace

    from tomgs_recon.stages.distributed import run_tasks

    outcomes = run_tasks(map_submaps.map_submap, [replace(t, progress=False) for t in tasks], use_ray=True,
                         address=cfg.ray_address)
    failed = [o for o in outcomes if not o.ok]
    if failed:
        raise TomgsError(f"submap {failed[0].index} failed on Ray ({failed[0].error_type}: {failed[0].error}); "
                         "rerun to resume the others from map/submaps/")
    return [o.value for o in outcomes]


def _map_submaps(ws: Workspace, cfg: MapStageConfig, n_sub: int, kfs, support, T_all, med, pts, cam,
                 mapper_cfg: MapConfig, key: str, rad, pattern, pixel_mask, force: bool) -> _Outcome:
    """``n_sub`` overlapping submaps mapped one by one (each resumable), merged by ownership."""
    subs, views, flags, kf_owner, med = map_submaps.plan_submaps(kfs, support, T_all, med, pts, cam,
                                                                 n_sub, cfg.submaps)
    if ws.map_checkpoint.exists():   # a single map's state: not this run's
        ws.map_checkpoint.unlink()
    remove_submaps(ws, keep=len(subs))
    tasks = [map_submaps.SubmapTask(str(ws.root), s.index, len(subs), v, f, T_all[v], cam, mapper_cfg,
                                    map_submaps.submap_key(key, s.index, v), rad, pattern, pixel_mask,
                                    force, cfg.progress)
             for s, v, f in zip(subs, views, flags)]
    results = _run_submap_tasks(tasks, cfg)
    merged = map_submaps.merge_results(results, kfs, T_all[kfs], med, cam, kf_owner, cfg.submaps,
                                       tasks=tasks)
    log = map_submaps.merged_log(results, merged)
    return _Outcome(merged["ply"], len(merged["ply"]["means"]), merged["used"], merged["dropped"],
                    merged["support_used"], log, merged["appearance"], merged["cell_px"],
                    merged["sensor_field"], merged["drift"])



def _check_proxy_depth(ws: Workspace, kfs: list[int], fits: list[dict]) -> None:
    """Warn about keyframes whose tracked depth is used unverified; stop with the reason when no
    keyframe has any depth to start the map from (an empty map is not an artifact to write)."""
    unverified = [f["index"] for f in fits if f["unverified"]]
    if unverified:
        _log.warning(f"map: {len(unverified)} of {len(kfs)} keyframes have too few multi-view-consistent "
                    f"depth pixels (baseline too small?); their tracked depth is used unverified")
    if not any(f["valid_fraction"] > 0 for f in fits):
        raise TrackingFailure(f"map: none of the {len(kfs)} mapping keyframes has a valid depth pixel in "
                              f"{ws.tracking_depth_dir} (too few tracked points to start a map); "
                              f"track a longer stretch of the recording or one with more motion")

def run(ws: Workspace, cfg: MapStageConfig | None = None, force: bool = False) -> StageResult:
    cfg = cfg or MapStageConfig()
    cfg.check()
    params = asdict(cfg)
    for how in ("progress", "ray", "ray_address"):   # how the map is computed, not what it is
        params.pop(how)
    if str(cfg.submaps.count) == "1":   # one map: the parameters (and so the fingerprint) of a plain run
        params.pop("submaps")
    if cfg.mapper.densification == "tomgs":   # the default strategy: a plain run's fingerprint as before
        params["mapper"].pop("densification")
    inputs = [ws.frames_json, ws.camera_json, ws.raw_dir, ws.enhanced_dir, ws.tracking_dir, ws.mask_png]
    if cfg.use_prior and ws.priors_dir.exists():
        inputs.append(ws.priors_dir)
    outputs = [ws.splats_ply, ws.proxy_depth_dir, ws.train_log_json, ws.map_frames_json, ws.radiometry_json]

    def work() -> dict:
        t_start = time.perf_counter()
        frames = read_frames(ws)
        cam = read_camera(ws)
        kfs, lost = _keyframes(ws)
        n = len(frames)
        bad = [k for k in kfs if not 0 <= k < n]
        if bad:
            raise InputError(f"{ws.keyframes_json}: keyframe index {bad[0]} outside 0..{n - 1}")
        heldout = [i for i in range(n) if is_heldout(i, cfg.holdout_every)]
        kfs = [k for k in kfs if not is_heldout(k, cfg.holdout_every)]
        if not kfs:
            raise InputError(f"{ws.keyframes_json}: every keyframe is a held-out frame (every "
                             f"{cfg.holdout_every}th); nothing to map")
        support = support_frames(kfs, n, cfg.support_gap,
                                 exclude=lost + heldout + [i for i, f in enumerate(frames) if f.no_info])
        T_all = _frame_poses(ws, frames)
        unposed = [k for k in kfs + support if not np.isfinite(T_all[k]).all()]
        if unposed:
            raise InputError(f"{ws.trajectory_txt}: no pose for mapping frame {unposed[0]}")
        kind = _prior_kind(ws) if cfg.use_prior else None
        # --- what the map fits: NUC-corrected counts (14/16-bit input) or the enhanced frames ------
        first = next((f for f in frames if not f.no_info), frames[0])
        deep = ws.raw_dir.is_dir() and read_raw(ws, first).dtype == np.uint16
        target = ("radiometric" if deep else "enhanced") if cfg.target == "auto" else cfg.target
        if target == "radiometric" and not deep:
            raise InputError(f"{ws.raw_dir}: 8-bit raw frames have no radiometry (use --target enhanced)")
        mapper_cfg = radiometric_mapper_config(cfg.mapper, cfg.sensor_field_px) if target == "radiometric" \
            else cfg.mapper
        rad = pattern = None
        nuc_figs: dict = {}
        if target == "radiometric":
            usable = np.array([not f.no_info and not is_heldout(i, cfg.holdout_every) and i not in lost
                               for i, f in enumerate(frames)])
            corrected, pattern, nuc_figs = radiometric_frames(ws, frames, cfg, usable)
            pm = (read_image(ws.mask_png) > 0) if ws.mask_png.exists() else None
            rad = fit_normalisation(_Indexed(corrected, sorted(kfs + support)),
                                    mask=pm if pm is not None and pm.shape == (cam.height, cam.width) else None)
            rad = rad.with_calibration(*calibration(cfg))
            load_view = lambda k: rad.normalise(corrected[k])  # noqa: E731
        else:
            load_view = lambda k: read_enhanced(ws, k, (cam.height, cam.width)) / np.float32(255)  # noqa: E731
        # --- proxy depth per keyframe (eq. 12-13), written as it is computed: the mapper reads
        # it back from WS/proxy_depth/ when it needs a view, so no keyframe's depth stays here ---
        n_sub = submap_count(str(cfg.submaps.count), len(kfs), cfg.submaps)
        shape = (cam.height, cam.width)
        fits, med, pts = [], [], []
        clean_stale_tmp(ws.root)
        with atomic_dir(ws.proxy_depth_dir) as tmp:
            for k in kfs:
                dp = ws.tracking_depth(k)
                if not dp.exists():
                    raise MissingArtifactError(f"{dp}: missing keyframe depth (run `tomgs track` first)")
                d = read_depth(dp)
                if d.shape != shape:
                    d = cv2.resize(d, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
                v = _read_valid(ws.tracking_valid(k), d.shape)
                prior = read_depth(ws.prior_frame(k)) if kind and ws.prior_frame(k).exists() else None
                r = proxy_depth(d, v, prior, kind or "depth", cfg.proxy)
                write_depth(ws.proxy_depth(k, tmp), r.depth, preview=True)
                write_png(ws.proxy_valid(k, tmp), (r.valid * 255).astype(np.uint8))
                if n_sub > 1:   # what the split needs of each keyframe's depth
                    med.append(map_submaps.median_depth(r.depth, r.valid))
                    pts.append(sample_points(r.depth, r.valid, T_all[k], cam.K, cfg.submaps.sample_step))
                fin = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731  (JSON has no NaN)
                fits.append({"index": k, "scale": fin(r.scale), "shift": fin(r.shift), "residual": fin(r.residual),
                             "fit_pixels": r.fit_pixels, "used_prior": r.used_prior, "unverified": r.unverified,
                             "valid_fraction": float(r.valid.mean())})
            _check_proxy_depth(ws, kfs, fits)   # raising here leaves the previous proxy_depth/ as it was
            write_proxy_depth_meta(tmp / ws.proxy_depth_meta_json.name, kind, fits)
        # --- mapping with resume ------------------------------------------------------------
        ws.map_dir.mkdir(parents=True, exist_ok=True)
        clean_stale_tmp(ws.map_dir)
        cache = FingerprintCache(ws.fingerprint_cache_json)   # run_stage just hashed these inputs
        key = stage_fingerprint(params, {str(p): fingerprint_path(p, cache) for p in inputs})
        pixel_mask = None
        if ws.mask_png.exists():  # static mask: 0 = ignore, non-zero = use (COLMAP convention)
            pixel_mask = read_image(ws.mask_png) > 0
            if pixel_mask.shape != (cam.height, cam.width):
                raise InputError(f"{ws.mask_png}: {pixel_mask.shape[1]}x{pixel_mask.shape[0]}, "
                                 f"camera is {cam.width}x{cam.height}")
        if n_sub > 1:
            out = _map_submaps(ws, cfg, n_sub, kfs, support, T_all, med, pts, cam, mapper_cfg, key,
                               rad, pattern, pixel_mask, force)
        else:
            out = _map_single(ws, cfg, kfs, support, T_all, cam, mapper_cfg, key, load_view, pixel_mask, force)
            remove_submaps(ws)
        used, dropped, support_used, log = out.used, out.dropped, out.support_used, out.log
        extra, comments = {}, []
        arrays = out.arrays
        if rad is not None:   # the radiometric value travels beside the colour (ignored by viewers)
            extra["counts"] = rad.to_counts(arrays["gray"])
            comments.append(f"tomgs radiometry: gray is (counts - {rad.lo:.3f}) / {rad.span:.3f}")
            if rad.calibrated:
                extra["kelvin"] = rad.to_kelvin(extra["counts"])
                comments.append(f"tomgs kelvin = {rad.kelvin_per_count:.6g} * counts + {rad.kelvin_offset:.6g}")
        write_splat_ply(ws.splats_ply, **arrays, extra=extra, comments=comments)
        write_radiometry(ws.radiometry_json, target, rad.to_dict() if rad is not None else None)
        if pattern is not None:
            write_float_image(ws.nuc_pattern_npy, pattern)
        elif ws.nuc_pattern_npy.exists():
            ws.nuc_pattern_npy.unlink()
        if out.appearance is not None:
            write_appearance(ws.appearance_npz, AppearanceGrids(
                out.appearance, np.asarray(used), out.cell_px, cam.width, cam.height, out.field, out.drift))
        elif ws.appearance_npz.exists():
            ws.appearance_npz.unlink()
        write_train_log(ws.train_log_json, TrainLog(
            dict(log), used, dropped, kfs, support_used, fits, asdict(mapper_cfg), target,
            rad.to_dict() if rad is not None else None, nuc_figs))
        _loss_curve_png(ws.loss_curve_png, log)
        write_map_frames(ws, MapFrames(used, dropped, support_used))
        n_it = len(log["iter"])
        tail = log["loss"][-50:] if log["loss"] else [float("nan")]
        res = [f["residual"] for f in fits if f["used_prior"]]
        figs = {
            "keyframes": len(kfs), "keyframes_used": len(used) - len(support_used),
            "support_views": len(support_used), "gaussians": out.n_gaussians,
            "iterations": n_it, "final_loss": float(np.mean(tail)), "backend": log["backend"],
            "render_ms": round(log["render_ms"], 2), "map_seconds": round(log["seconds"], 1),
            "s_per_keyframe": round(log["seconds"] / max(len(used) - len(support_used), 1), 2),
            "prior": kind or "none", "prior_fit_residual": float(np.median(res)) if res else None,
            "resumed": bool(log["resumed"]), "seconds": round(time.perf_counter() - t_start, 1),
            "target": target,
        }
        if "submaps" in log:
            figs["submaps"] = len(log["submaps"])
            figs["submap_gaussians"] = [s["gaussians_kept"] for s in log["submaps"]]
            figs["submaps_reused"] = sum(s["reused"] for s in log["submaps"])
        if rad is not None:
            figs["counts_range"] = [round(rad.lo, 1), round(rad.hi, 1)]
        if log["messages"]:
            figs["warning"] = log["messages"][0]
        return figs

    return run_stage(ws, "map", params, inputs, outputs, work, force=force)
