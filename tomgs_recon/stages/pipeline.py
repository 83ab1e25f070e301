"""``tomgs run``: ingest -> enhance -> depth -> track -> map -> render -> eval (-> mesh).

Each stage is the same runner its own subcommand calls, with its documented defaults plus the
overrides given here, so a stage that is already up to date is skipped (the manifest decides)
and a rerun of a finished workspace does no work. A stage that fails stops the run with its
one-line error; the stages after it are not attempted.
"""
from __future__ import annotations

import dataclasses
import importlib
import time
import typing
from dataclasses import dataclass, field

from tomgs_formats.lock import workspace_lock
from tomgs_formats.manifest import StageResult
from tomgs_formats.outputs import check_workspace_root
from tomgs_formats.sequence import SequenceFolder
from tomgs_formats.workspace import Workspace
from tomgs_recon.stages.progress import progress_bar

STAGE_ORDER = ("ingest", "enhance", "depth", "track", "map", "render", "eval", "mesh")


@dataclass
class PipelineConfig:
    input: str
    """raw input (as for tomgs ingest)"""
    mesh: bool = False
    """also extract a TSDF mesh"""
    depth_model: str = "auto"
    """auto: `external` from INPUT/prior when present, else none"""
    overrides: dict[str, dict] = field(default_factory=dict)
    """stage -> {config field: value}"""
    force: bool = False
    """redo every stage"""


def stage_module(name: str):
    return importlib.import_module(f"tomgs_recon.stages.{name}")


def config_class(name: str):
    """The config dataclass a stage runner takes (from ``run``'s type hints)."""
    mod = stage_module(name)
    hint = typing.get_type_hints(mod.run)["cfg"]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint  # unwrap ``Config | None``


def _build(cls, overrides: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    flat = {k: v for k, v in overrides.items() if "." not in k}
    nested: dict[str, dict] = {}
    for k, v in overrides.items():
        if "." in k:
            head, rest = k.split(".", 1)
            nested.setdefault(head, {})[rest] = v
    unknown = (set(flat) | set(nested)) - set(names)
    if unknown:
        raise ValueError(f"stage {where!r} has no option(s) {sorted(unknown)} (known: {sorted(names)})")
    kwargs = {f.name: None for f in names.values()
              if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    kwargs.update(flat)
    hints = typing.get_type_hints(cls)
    for head, sub in nested.items():
        kwargs[head] = _build(hints[head], sub, f"{where}.{head}")
    return cls(**kwargs)


def make_config(name: str, **overrides):
    """A stage config with its documented defaults and the given overrides.

    Nested config fields are addressed with dots (``"mapper.backend"``); unknown keys are rejected.
    """
    return _build(config_class(name), overrides, name)


def default_overrides(cfg: PipelineConfig) -> dict[str, dict]:
    out: dict[str, dict] = {s: {} for s in STAGE_ORDER}
    out["ingest"]["input"] = cfg.input
    model = cfg.depth_model
    prior_dir = SequenceFolder(cfg.input).prior_dir
    if model == "auto":
        model = "external" if prior_dir.is_dir() else "none"
    out["depth"]["model"] = model
    if model == "external" and prior_dir.is_dir():
        fields = {f.name for f in dataclasses.fields(config_class("depth"))}
        key = next(k for k in ("from_dir", "source", "from_", "src") if k in fields)
        out["depth"].setdefault(key, str(prior_dir))
    for s, o in cfg.overrides.items():
        out.setdefault(s, {}).update(o)
    return out


def run_pipeline(ws: Workspace, cfg: PipelineConfig) -> list[StageResult]:
    """Run every stage in order; returns their results (skipped ones included)."""
    check_workspace_root(ws.root)  # before the lock file makes a new folder non-empty
    stages = [s for s in STAGE_ORDER if s != "mesh" or cfg.mesh]
    over = default_overrides(cfg)
    results: list[StageResult] = []
    with workspace_lock(ws.root, "run"), progress_bar("tomgs run") as bar:
        for k, name in enumerate(stages):
            bar(k, len(stages), name)
            scfg = make_config(name, **over.get(name, {}))
            t0 = time.perf_counter()
            res = stage_module(name).run(ws, scfg, force=cfg.force)
            res.seconds = res.seconds or (time.perf_counter() - t0)
            results.append(res)
        bar(len(stages), len(stages), "done")
    return results


def summary_rows(results: list[StageResult]) -> list[tuple[str, str, str]]:
    """(stage, time, key figures) rows for the final summary table."""
    rows = []
    for r in results:
        figs = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in r.figures.items() if not isinstance(v, (dict, list)))
        rows.append((r.name, "skipped" if r.skipped else f"{r.seconds:.1f} s", figs))
    return rows


def headline(results: list[StageResult]) -> list[str]:
    """The run's key lines: how the camera was calibrated, how many frames were posed (and how),
    and the held-out image quality."""
    figs = {r.name: r.figures for r in results}
    out = []
    ing = figs.get("ingest", {})
    if "calibration" in ing:
        out.append(f"camera: {ing['calibration']}")
    tr = figs.get("track", {})
    if tr:
        n = tr.get("frames")
        reg = tr.get("registered", (n - tr.get("failed_frames", 0)) if n else None)
        how = tr.get("method", "flow") + (f" ({tr['method_reason']})" if tr.get("method_reason") else "")
        if n:
            main = tr.get("main_component_frames", reg)
            split = (f"; {main} in the main component, which map, render and eval use"
                     if main is not None and main != reg else "")
            out.append(f"posed: {reg}/{n} frames ({100 * reg / n:.0f} %) by {how}{split}")
    ev = figs.get("eval", {})
    if isinstance(ev.get("psnr"), (int, float)):
        out.append(f"held-out: PSNR {ev['psnr']:.2f} dB, SSIM {ev.get('ssim', float('nan')):.3f} on "
                   f"{ev.get('n_renders', '?')} views never used for mapping")
    elif "renders" in ev:
        out.append(f"held-out: {ev['renders']}")
    return out

