"""``tomgs enhance WS``: ``WS/raw`` -> ``WS/enhanced/NNNNNN.png`` (8-bit) + frozen/gap flags.

Reads the raw frames listed in ``WS/frames.json``, converts them with the chosen method
(default Fieldscale in sequence mode), writes the 8-bit frames inside ``atomic_dir``, marks
flat-field (NUC) repeats as ``frozen`` and timestamp gaps as ``gap_before`` in ``frames.json``
(other flags are kept). Frozen frames still get enhanced images. Dead frames (``dropout``, flagged
by ingest) enter no temporal statistic (field EMA, windows, ranges, the fixed-pattern median), so
the frames after one come out as if it were absent; their own enhanced image is black. ``--report`` adds
``WS/enhanced/report.json`` and ``WS/enhanced/report/contact_sheet.png`` comparing every method
(the sheet sits in a sub-folder so that ``enhanced/*.png`` holds only frames).

Defaults: Fieldscale with the paper-reproduction settings of the reference README (T_LES = 100,
7 message-passing rounds, gamma 1.5, CLAHE 2.0/8x8 on) run in sequence mode (field EMA 0.1/0.9,
the reference's video option). The README's video example turns CLAHE off and uses T_LES = 400;
CLAHE stays on here because the paper's pipeline uses it, it raises local contrast for the
feature tracker and depth network, and on the real Fieldscale frames it does not add flicker
(``--report`` / ``bench/enhance.py`` measure it; ``--no-clahe`` / ``--t-les 400`` give the video
example). ``ms_per_frame`` times the conversion only (frame reading excluded, except the range
pass of ``fixed``).
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from tomgs_formats.frames import (FLAG_DROPOUT, FLAG_FROZEN, FLAG_GAP_BEFORE, FrameRecord, raw_path, read_frames,
                                  write_frames)
from tomgs_formats.images import read_image, write_png
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.reports import write_enhance_report
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.enhance import METHODS, EnhanceOptions, detect_frozen, iter_enhance
from tomgs_recon.enhance.baselines import to_three_channel
from tomgs_recon.enhance.nuc import CorrectedFrames, NUCConfig, estimate_fixed_pattern
from tomgs_recon.enhance.quality import contact_sheet, frame_figures, sequence_figures
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar



@dataclass
class EnhanceConfig(EnhanceOptions):
    """The stage's options: every method's options (:class:`EnhanceOptions`, inherited so they are
    declared once) plus the method, the report and the fixed-pattern removal."""

    method: str = "fieldscale"
    """fieldscale | shin | clahe | minmax | percentile | fixed"""
    three_channel: bool = False
    """replicate gray into 3 channels"""
    report: bool = False
    """write report.json + contact sheet comparing all methods"""
    report_frames: int = 60
    """contiguous frames (from the middle) the report compares on"""
    sheet_columns: int = 4
    """frames shown per method in the contact sheet"""
    nuc: bool = True
    """scene-based removal of residual fixed-pattern noise (nuc.py)"""
    nuc_sigma: float = 4.0
    """px, high-pass scale of the pattern estimate"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("method", self.method, METHODS)
        checks.at_least("window", self.window, 1)
        checks.at_least("bins", self.bins, 2)
        checks.within("lo_pct", self.lo_pct, 0.0, 100.0)
        checks.within("hi_pct", self.hi_pct, 0.0, 100.0)
        if self.lo_pct >= self.hi_pct:
            raise InputError(f"lo_pct {self.lo_pct} must be below hi_pct {self.hi_pct}")
        checks.at_least("report_frames", self.report_frames, 1)
        checks.at_least("sheet_columns", self.sheet_columns, 1)

    def options(self) -> EnhanceOptions:
        """The method options alone."""
        return EnhanceOptions(**{f.name: getattr(self, f.name) for f in fields(EnhanceOptions)})


class RawFrames:
    """Lazy, indexable view of the raw frames (read on access; the last few are cached)."""

    def __init__(self, paths: list[Path], cache: int = 4):
        self.paths = paths
        self._cache: dict[int, np.ndarray] = {}
        self._size = cache
        self._shape = None

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self._cache:
            img = read_image(self.paths[i])
            if self._shape is None:
                self._shape = (img.shape, img.dtype)
            elif (img.shape, img.dtype) != self._shape:
                raise InputError(f"{self.paths[i]}: {img.dtype} {img.shape[1]}x{img.shape[0]}, expected "
                                 f"{self._shape[1]} {self._shape[0][1]}x{self._shape[0][0]} like frame 0")
            if len(self._cache) >= self._size:
                del self._cache[next(iter(self._cache))]
            self._cache[i] = img
        return self._cache[i]


def _raw_paths(ws: Workspace, frames: list[FrameRecord]) -> list[Path]:
    return [raw_path(ws, f) for f in frames]


def _frames_digest(frames: list[FrameRecord]) -> str:
    """Fingerprint of frames.json without the flags this stage writes (so rewriting them does not
    invalidate the stage)."""
    rows = [[f.index, f.name, f.timestamp] + ([FLAG_DROPOUT] if f.dropout else []) for f in frames]
    blob = json.dumps(rows)
    return hashlib.sha1(blob.encode()).hexdigest()


def _update_flags(ws: Workspace, frames: list[FrameRecord], frozen: np.ndarray, gap: np.ndarray) -> bool:
    changed = False
    for f, fz, gp in zip(frames, frozen, gap):
        keep = [x for x in f.flags if x not in (FLAG_FROZEN, FLAG_GAP_BEFORE)]
        new = keep + ([FLAG_FROZEN] if fz else []) + ([FLAG_GAP_BEFORE] if gp else [])
        if new != f.flags:
            f.flags, changed = new, True
    if changed:
        write_frames(ws, frames)
    return changed


def _report(raw: RawFrames, cfg: EnhanceConfig, sheet_png: Path, sheet_name: str, dead: np.ndarray) -> dict:
    """Every method on a contiguous clip: figures per method + a contact sheet."""
    n = len(raw)
    m = min(n, cfg.report_frames)
    start = (n - m) // 2
    clip = [raw[i] for i in range(start, start + m)]
    cols = np.unique(np.linspace(0, m - 1, min(cfg.sheet_columns, m)).round().astype(int))
    variants = [(name, name, {}) for name in METHODS]
    variants.insert(1, ("fieldscale-frame", "fieldscale", {"per_frame": True}))
    figures, rows = {}, {}
    base = asdict(cfg.options())
    for label, method, extra in variants:
        opts = EnhanceOptions(**{**base, **extra})
        t0 = time.perf_counter()
        out = list(iter_enhance(clip, method, opts, skip=dead[start:start + m]))
        ms = (time.perf_counter() - t0) * 1e3 / max(m, 1)
        figures[label] = {**sequence_figures(out), "ms_per_frame": ms}
        rows[label] = [out[c] for c in cols]
    sheet = contact_sheet(rows)
    sheet_png.parent.mkdir(parents=True, exist_ok=True)
    write_png(sheet_png, sheet)
    return {"frames": [start, start + m], "sheet_frames": [int(start + c) for c in cols],
            "sheet": sheet_name, "methods": figures,
            "options": {k: v for k, v in asdict(cfg).items() if k not in ("report",)}}


def run(ws: Workspace, cfg: EnhanceConfig, force: bool = False) -> StageResult:
    ws = Workspace(ws) if not isinstance(ws, Workspace) else ws
    cfg.check()
    if not ws.raw_dir.is_dir():
        raise MissingArtifactError(f"{ws.raw_dir}: missing (run `tomgs ingest` first)")
    frames = read_frames(ws)
    if not frames:
        raise InputError(f"{ws.frames_json}: no frames")
    paths = _raw_paths(ws, frames)
    outputs = [ws.enhanced_frame(f.index) for f in (frames[0], frames[-1])]
    if cfg.report:
        outputs.append(ws.enhance_report_json)
    params = {**asdict(cfg), "frames_digest": _frames_digest(frames)}

    def work() -> dict:
        raw = RawFrames(paths)
        t0 = time.perf_counter()
        frozen, gap = detect_frozen(raw, [f.timestamp for f in frames])
        t_frozen = time.perf_counter() - t0
        dead = np.array([f.dropout for f in frames], bool)
        pattern, nuc_figs = estimate_fixed_pattern(raw, NUCConfig(enabled=cfg.nuc, sigma=cfg.nuc_sigma),
                                                   usable=~(np.asarray(frozen, bool) | dead))
        raw = CorrectedFrames(raw, pattern)
        n = len(frames)
        conv_s = 0.0
        figs: list[dict] = []
        means: list[float] = []
        with atomic_dir(ws.enhanced_dir) as tmp, progress_bar(f"enhance {cfg.method}") as bar:
            it = iter_enhance(raw, cfg.method, cfg.options(), skip=dead)
            for k, f in enumerate(frames):
                raw[k]  # read outside the timed conversion
                t1 = time.perf_counter()
                img = next(it)
                conv_s += time.perf_counter() - t1
                if not dead[k]:  # a black dead frame would read as flicker
                    figs.append(frame_figures(img))
                    means.append(float(img.mean()))
                write_png(Path(tmp) / f"{frame_stem(f.index)}.png", to_three_channel(img) if cfg.three_channel else img)
                bar(k + 1, n, "")
            sheet = ws.enhance_report_sheet_png.relative_to(ws.enhanced_dir)
            report = _report(raw, cfg, Path(tmp) / sheet, str(sheet), dead) if cfg.report else None
            if report is not None:
                report["run"] = {"method": cfg.method, "frames": n}
                write_enhance_report(Path(tmp) / ws.enhance_report_json.name, report)
        _update_flags(ws, frames, frozen, gap)
        out = {
            "frames": n,
            "method": cfg.method + ("-reference" if cfg.reference and cfg.method == "fieldscale" else ""),
            "ms_per_frame": round(conv_s * 1e3 / n, 3),
            "frozen": int(frozen.sum()),
            "gaps": int(gap.sum()),
            "dropout": int(dead.sum()),
            "frozen_ms_per_frame": round(t_frozen * 1e3 / n, 3),
            "entropy": round(float(np.mean([g["entropy"] for g in figs])), 3),
            "rms_local_contrast": round(float(np.mean([g["rms_local_contrast"] for g in figs])), 3),
            "saturated_pct": round(float(np.mean([g["saturated_pct"] for g in figs])), 3),
            "flicker": round(float(np.mean(np.abs(np.diff(means)))) if len(means) > 1 else 0.0, 4),
        }
        out.update(nuc_figs)
        if report is not None:
            out["report"] = str(ws.enhance_report_json)
        return out

    return run_stage(ws, "enhance", params, inputs=[ws.raw_dir], outputs=outputs, work=work, force=force)
