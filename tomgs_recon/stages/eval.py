"""``tomgs eval``: trajectory error against ground truth and image metrics of held-out renders.

Writes ``WS/eval/``: ``metrics.json`` (all figures), ``WS/eval/metrics.md`` (a generated table in the paper's
style), ``per_frame.csv`` (PSNR/SSIM/LPIPS per held-out render; ``psnr_canonical`` /
``ssim_canonical`` for the renders without the keyframe appearance when ``WS/renders/canonical/``
exists), ``ate_per_frame.csv``, and the
plots ``trajectory_top.png``, ``ate_over_time.png``, ``contact_sheet.png``.

Side by side per held-out view: ``psnr`` (the paper's protocol: the 8-bit render against the
enhanced frame), ``psnr_ply`` (the map alone, as the PLY holds it, against the held-out frame in
the same sequence-wide tone map as the map — the radiometric normalisation of its NUC-corrected
counts, or the enhanced frame for an 8-bit map — after only a global gain/offset least-squares fit
per frame). For a radiometric map with a camera-fixed sensor field the normalisation includes the
sequence-wide flat field: the field's gain and offset shading (one field for the whole sequence,
learned by the mapper from the mapping frames only, stored in ``WS/map/appearance.npz``) is removed
from the frame, as a low-frequency NUC would; the frame's own drift shape stays in it.
``psnr_ply_no_flat_field`` is the same figure without that correction, ``psnr_ply_flat_field``
also removes the frame's drift shape at its amplitude fitted in time from the mapping frames. For
radiometric maps ``radiometric_mae_counts`` (the 16-bit render against the
NUC-corrected raw frame) and, when calibrated, ``temperature_mae_k`` / ``temperature_rmse_k``
against the raw frame in the same calibration and, with ``gt_temperature`` (a folder of
per-frame kelvin ``.npy`` files named like the input frames, as ``tomgs simulate --temperature``
writes), ``temperature_mae_gt_k`` / ``temperature_rmse_gt_k`` against ground truth.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tomgs_formats import trajectory as traj_io
from tomgs_formats.weights import find_lpips_weights, read_state_dict
from tomgs_formats.frames import read_enhanced
from tomgs_formats.images import read_image, write_png
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.reports import write_csv, write_metrics
from tomgs_formats.workspace import EvalFolder, Workspace, atomic_dir
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.evaluation import plots
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.evaluation.image_metrics import psnr, ssim
from tomgs_recon.evaluation.lpips import AlexLPIPS, lpips_distance, lpips_from_states
from tomgs_recon.geometry.align import associate
from tomgs_recon.stages import checks


@dataclass
class EvalConfig:
    gt: str | None = None
    """ground-truth file; default WS/groundtruth.txt when present"""
    gt_format: str = "auto"
    """tum | kitti | euroc | auto"""
    align: str = "sim3"
    """Sim(3) Umeyama, the monocular protocol (evo -as)"""
    max_time_diff: float = 0.02
    """s, association tolerance of estimate and ground truth"""
    lpips: bool = True
    """compute LPIPS when its weights are present locally"""
    sheet_frames: int = 6
    """rows of the contact sheet"""
    gt_temperature: str | None = None
    """folder of ground-truth temperature images (kelvin .npy per frame)"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("gt_format", self.gt_format, ("auto", "tum", "kitti", "euroc"))
        checks.positive("max_time_diff", self.max_time_diff)
        checks.at_least("sheet_frames", self.sheet_frames, 0)


def _gt_path(ws: Workspace, cfg: EvalConfig) -> Path | None:
    if cfg.gt:
        p = Path(cfg.gt)
        if not p.exists():
            raise InputError(f"{p}: ground-truth file not found")
        return p
    return ws.gt_trajectory if ws.gt_trajectory.exists() else None


def evaluate_trajectory(ws: Workspace, cfg: EvalConfig, out: EvalFolder) -> dict:
    if not ws.trajectory_txt.exists():
        raise MissingArtifactError(f"{ws.trajectory_txt}: missing (run `tomgs track` first)")
    gt = _gt_path(ws, cfg)
    if gt is None:
        return {"ate": "unavailable: no ground truth (give --gt FILE)"}
    t_est, T_est = traj_io.read_tum(ws.trajectory_txt)
    t_gt, T_gt = traj_io.read_groundtruth(gt, cfg.gt_format)
    if t_gt is None:  # index-aligned (KITTI)
        if len(T_gt) != len(T_est):
            raise InputError(f"{gt}: {len(T_gt)} poses but the trajectory has {len(T_est)} frames "
                             "(index-aligned formats need one pose per frame)")
        i_e, i_g = np.arange(len(T_est)), np.arange(len(T_gt))
    else:
        i_e, i_g = associate(t_est, t_gt, cfg.max_time_diff)
    if len(i_e) < 3:
        raise InputError(f"{gt}: only {len(i_e)} poses match the trajectory's timestamps "
                         f"within {cfg.max_time_diff} s")
    res = ate(T_est[i_e, :3, 3], T_gt[i_g, :3, 3], align=cfg.align)
    write_png(out.trajectory_top_png, plots.trajectory_top_view(res.aligned_positions, T_gt[i_g, :3, 3]))
    write_png(out.ate_over_time_png, plots.error_over_time(t_est[i_e], res.errors))
    write_csv(out.ate_per_frame_csv, ["timestamp", "error"],
              [[f"{t:.6f}", f"{e:.6f}"] for t, e in zip(t_est[i_e], res.errors)])
    figs = res.figures()
    figs["ate_align"] = cfg.align
    figs["gt_file"] = str(gt)
    return figs


def load_lpips(device: str = "cpu") -> tuple[AlexLPIPS | None, str]:
    """(model, "") when both LPIPS weight files are found locally and fit, else (None, reason)."""
    bb, ln, reason = find_lpips_weights()
    if reason:
        return None, reason
    try:
        return lpips_from_states(read_state_dict(bb, "LPIPS backbone"), read_state_dict(ln, "LPIPS weights"),
                                 device), ""
    except Exception as e:  # corrupt / wrong files: report, never fall back to random weights
        return None, f"LPIPS weights unusable ({type(e).__name__}: {str(e).strip().splitlines()[0][:200]})"


def _psnr_fit(alone: np.ndarray, target: np.ndarray) -> float:
    """PSNR of the map alone against ``target`` after their per-frame 2-parameter gain/offset fit."""
    from tomgs_recon.mapping.radiometry import fit_gain_offset

    g, o = fit_gain_offset(alone, target)
    return psnr(np.clip(g * alone + o, 0, 1), np.clip(target, 0, 1))


def _render_term_fit(ws: Workspace) -> int:
    """The ``term_fit`` that `tomgs render` ran with (its default when unrecorded)."""
    from tomgs_formats.manifest import Manifest
    from tomgs_recon.stages.render import RenderConfig

    rec = Manifest(ws).stage("render") or {}
    return int((rec.get("params") or {}).get("term_fit", RenderConfig().term_fit))


class _Radiometric:
    """The held-out frames' references of a radiometric map (NUC-corrected counts, kelvin)."""

    def __init__(self, ws: Workspace, cfg: EvalConfig):
        from tomgs_formats.frames import read_frames
        from tomgs_formats.radiometry import read_float_image, read_radiometry
        from tomgs_recon.mapping.radiometry import Radiometry

        target, doc = read_radiometry(ws.radiometry_json)
        self.ws, self.cfg = ws, cfg
        self.rad = Radiometry(**doc) if target == "radiometric" else None
        self.pattern = read_float_image(ws.nuc_pattern_npy) if self.rad and ws.nuc_pattern_npy.exists() else None
        self.records = {f"{f.index:06d}": f for f in read_frames(ws)} if self.rad else {}
        self.gt_dir = Path(cfg.gt_temperature) if cfg.gt_temperature else None
        from tomgs_formats.appearance import read_appearance
        self.app = read_appearance(ws.appearance_npz) if self.rad and ws.appearance_npz.exists() else None
        self.term_fit, self.breaks = _render_term_fit(ws), ()
        if self.rad:
            from tomgs_recon.mapping.appearance import drift_segments

            self.breaks = drift_segments([f.frozen for f in self.records.values()])
        if self.gt_dir is not None and not self.gt_dir.is_dir():
            raise InputError(f"{self.gt_dir}: ground-truth temperature folder not found")

    def counts(self, stem: str) -> np.ndarray:
        from tomgs_recon.enhance.nuc import apply_fixed_pattern
        from tomgs_formats.frames import read_raw

        return apply_fixed_pattern(read_raw(self.ws, self.records[stem]), self.pattern).astype(np.float64)

    def figures(self, stem: str, canon: np.ndarray | None, shape) -> dict:
        """Per-frame radiometric figures (empty for an 8-bit map)."""
        import cv2
        from tomgs_formats.radiometry import read_float_image

        if self.rad is None:
            return {}
        ref = self.counts(stem)
        rp = self.ws.renders.radiometric(stem)
        if not rp.exists():
            raise MissingArtifactError(f"{rp}: radiometric render missing (rerun `tomgs render`)")
        c = read_image(rp).astype(np.float64)
        target = self.rad.normalise(ref)
        alone = canon if canon is not None else self.rad.normalise(c)
        row = {"psnr_ply": _psnr_fit(alone, target), "radiometric_mae_counts": float(np.abs(c - ref).mean())}
        if self.app is not None and self.app.field is not None:
            # the sequence-wide flat field (learned without the frame), then also the frame's drift shape
            from tomgs_recon.mapping.appearance import remove_sensor_field, terms_in_time

            row["psnr_ply_no_flat_field"] = row["psnr_ply"]
            row["psnr_ply"] = _psnr_fit(alone, remove_sensor_field(target, self.app.field))
            amp = float(terms_in_time(self.app.drift, self.app.frames, int(stem), self.term_fit, self.breaks))
            row["psnr_ply_flat_field"] = _psnr_fit(alone, remove_sensor_field(target, self.app.field, amp))
        kp = self.ws.renders.kelvin(stem)
        if self.rad.calibrated and kp.exists():
            k = read_float_image(kp).astype(np.float64)
            e = k - self.rad.to_kelvin(ref)
            row["temperature_mae_k"], row["temperature_rmse_k"] = float(np.abs(e).mean()), float(np.sqrt((e ** 2).mean()))
            if self.gt_dir is not None:
                gp = self.gt_dir / f"{Path(self.records[stem].name).stem}.npy"
                if not gp.exists():
                    raise InputError(f"{gp}: no ground-truth temperature for frame {stem}")
                gt = read_float_image(gp).astype(np.float64)
                if gt.shape != k.shape:
                    gt = cv2.resize(gt, (k.shape[1], k.shape[0]), interpolation=cv2.INTER_AREA)
                e = k - gt
                row["temperature_mae_gt_k"] = float(np.abs(e).mean())
                row["temperature_rmse_gt_k"] = float(np.sqrt((e ** 2).mean()))
        return row


def evaluate_renders(ws: Workspace, cfg: EvalConfig, out: EvalFolder) -> dict:
    renders = sorted(p for p in ws.renders_dir.glob("*.png")) if ws.renders_dir.is_dir() else []
    if not renders:
        return {"renders": "unavailable: no renders (run `tomgs render` first)"}
    model, reason = load_lpips() if cfg.lpips else (None, "disabled")
    rows, sheet = [], []
    n_sheet = min(cfg.sheet_frames, len(renders))   # evenly spread over the held-out views
    on_sheet = set(np.linspace(0, len(renders) - 1, n_sheet).round().astype(int).tolist()) if n_sheet else set()
    radio = _Radiometric(ws, cfg)
    for i, p in enumerate(renders):
        a = read_image(p).astype(np.float64) / 255.0
        if not p.stem.isdigit():
            raise InputError(f"{p}: not a held-out render (renders are named by frame index, NNNNNN.png)")
        b = read_enhanced(ws, int(p.stem)).astype(np.float64) / 255.0
        if a.shape != b.shape:
            raise InputError(f"{p}: render size {a.shape} differs from enhanced frame {b.shape}")
        row = {"frame": p.stem, "psnr": psnr(a, b), "ssim": ssim(a, b)}
        canon_p = ws.renders.canonical(p.stem)
        c = None
        if canon_p.exists():   # the map alone, without the keyframe appearance (see `tomgs render`)
            c = read_image(canon_p).astype(np.float64) / 255.0
            if radio.rad is None:
                row["psnr_canonical"], row["ssim_canonical"] = psnr(c, b), ssim(c, b)
        if radio.rad is not None:
            row.update(radio.figures(p.stem, c, a.shape))
        else:   # the map alone against the enhanced frame after a global gain/offset fit
            row["psnr_ply"] = _psnr_fit(c if c is not None else a, b)
        if model is not None:
            row["lpips"] = lpips_distance(model, a, b)
        rows.append(row)
        if i in on_sheet:
            err = np.clip(np.abs(a - b) * 4.0, 0, 1)
            sheet.append([(a * 255).astype(np.uint8), (b * 255).astype(np.uint8), (err * 255).astype(np.uint8)])
    keys = ["psnr", "ssim"] + (["lpips"] if model is not None else [])
    if all("psnr_canonical" in r for r in rows):
        keys += ["psnr_canonical", "ssim_canonical"]
    for k in ("psnr_ply", "psnr_ply_no_flat_field", "psnr_ply_flat_field", "radiometric_mae_counts", "temperature_mae_k", "temperature_rmse_k",
              "temperature_mae_gt_k", "temperature_rmse_gt_k"):
        if rows and all(k in r for r in rows):
            keys.append(k)
    write_csv(out.per_frame_csv, ["frame"] + keys, [[r["frame"]] + [f"{r[k]:.6f}" for k in keys] for r in rows])
    write_png(out.contact_sheet_png, plots.contact_sheet(sheet, ["render", "held-out frame", "|error| x4"]))
    figs = {"n_renders": len(rows)}
    for k in keys:
        figs[k] = float(np.mean([r[k] for r in rows]))
    for k in ("psnr", "psnr_ply", "psnr_ply_no_flat_field"):   # worst view beside the mean
        if k in keys:
            figs[f"{k}_min"] = float(np.min([r[k] for r in rows]))
    if radio.rad is not None:
        figs["map_target"] = "radiometric"
    if model is None:
        figs["lpips"] = f"unavailable: {reason}"
    return figs


def markdown_table(figs: dict) -> str:
    def f(k: str, fmt: str) -> str:
        v = figs.get(k)
        return format(v, fmt) if isinstance(v, (int, float)) else "n/a"

    head = ("| ATE RMSE | ATE % path | PSNR [dB] ↑ | PSNR PLY [dB] ↑ | SSIM ↑ | LPIPS ↓ | MAE [counts] ↓ "
            "| T MAE [K] ↓ | renders |")
    sep = "|---|---|---|---|---|---|---|---|---|"
    row = (f"| {f('ate_rmse', '.4f')} | {f('ate_rmse_percent_path', '.2f')} | {f('psnr', '.2f')} | "
           f"{f('psnr_ply', '.2f')} | {f('ssim', '.3f')} | {f('lpips', '.3f')} | "
           f"{f('radiometric_mae_counts', '.2f')} | {f('temperature_mae_k', '.3f')} | {figs.get('n_renders', 0)} |")
    notes = [f"- {k}: {v}" for k, v in figs.items() if isinstance(v, str) and v.startswith("unavailable")]
    if isinstance(figs.get("psnr_canonical"), float):
        notes.insert(0, f"- PSNR/SSIM with each held-out view's appearance interpolated from the keyframes around it; "
                        f"the map alone (canonical): {figs['psnr_canonical']:.2f} dB / {figs['ssim_canonical']:.3f}")
    return "\n".join([head, sep, row, ""] + notes) + "\n"


def run(ws: Workspace, cfg: EvalConfig, force: bool = False) -> StageResult:
    cfg.check()
    gt = cfg.gt or (str(ws.gt_trajectory) if ws.gt_trajectory.exists() else None)
    inputs = [ws.trajectory_txt, ws.renders_dir, ws.enhanced_dir] + ([Path(gt)] if gt else [])
    if ws.radiometry_json.exists():
        inputs += [ws.radiometry_json, ws.raw_dir]
    if cfg.gt_temperature:
        inputs.append(Path(cfg.gt_temperature))

    def work() -> dict:
        with atomic_dir(ws.eval_dir) as tmp:
            out = EvalFolder(tmp)
            figs = {}
            figs.update(evaluate_trajectory(ws, cfg, out))
            figs.update(evaluate_renders(ws, cfg, out))
            write_metrics(out, figs, markdown_table(figs))
        return {k: v for k, v in figs.items() if not isinstance(v, str) or k == "ate_align"}

    return run_stage(ws, "eval", asdict(cfg), inputs, [ws.metrics_json], work, force=force)
