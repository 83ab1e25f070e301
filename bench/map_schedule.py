"""Mapping schedules side by side: `tomgs map` + `tomgs render` + `tomgs eval` on copies of one workspace.

    python bench/map_schedule.py WS --config defaults --config 'name:FIELD=VALUE,FIELD=VALUE' [--out DIR]

WS is a workspace with a finished track stage (copied, never changed). Each ``--config`` is a
label, optionally followed by ``:`` and comma-separated ``MapConfig`` overrides (as ``bench/map.py
--set``). The configurations run one after the other in this process, so they share the machine's
load as evenly as a shared machine allows; each is timed in CPU seconds of the map stage (both
cores' time, ``resource.getrusage``), the figure that compares on a loaded machine. Printed per
configuration: map CPU and wall seconds, iterations, renders, Gaussians, seconds per keyframe,
held-out PSNR (mean and worst view) and the PLY-alone PSNR (mean and worst view).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap-linked modules)

from map_profile import set_field


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_config(src: Path, ws_dir: Path, overrides: list[str]) -> dict:
    """Map, render and evaluate one copy of ``src`` under ``overrides``; the figures of the three stages."""
    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages import eval as eval_stage
    from tomgs_recon.stages import render as render_stage
    from tomgs_recon.stages.map import MapStageConfig
    from tomgs_recon.stages.map import run as map_run

    if ws_dir.exists():
        shutil.rmtree(ws_dir)
    shutil.copytree(src, ws_dir, ignore=shutil.ignore_patterns("map", "renders", "eval", "export", "mesh"))
    ws = Workspace(ws_dir)
    cfg = MapStageConfig(progress=False)
    for kv in overrides:
        set_field(cfg.mapper, kv)
    c0, w0 = _cpu(), time.perf_counter()
    res = map_run(ws, cfg, force=True)
    map_cpu, map_wall = _cpu() - c0, time.perf_counter() - w0
    render_stage.run(ws, render_stage.RenderConfig(), force=True)
    ev = eval_stage.run(ws, eval_stage.EvalConfig(lpips=False), force=True)
    mf, ef = res.figures, ev.figures
    log = json.loads((ws_dir / "map" / "train_log.json").read_text()) if (ws_dir / "map" / "train_log.json").exists() else {}
    return {"map_cpu": map_cpu, "map_wall": map_wall, "iterations": mf.get("iterations"),
            "renders": (log.get("log") or log).get("renders"), "gaussians": mf.get("gaussians"),
            "keyframes": mf.get("keyframes_used"), "support": mf.get("support_views"),
            "s_per_keyframe": mf.get("s_per_keyframe"), "psnr": ef.get("psnr"), "psnr_min": ef.get("psnr_min"),
            "psnr_ply": ef.get("psnr_ply"), "psnr_ply_min": ef.get("psnr_ply_min"), "views": ef.get("n_renders")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ws", type=Path, help="a workspace with a finished track stage")
    ap.add_argument("--config", action="append", required=True, metavar="LABEL[:FIELD=VALUE,...]")
    ap.add_argument("--out", type=Path, default=None, help="keep the workspaces here (default: a temporary folder)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="tomgs-sched-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for spec in a.config:
            label, _, rest = spec.partition(":")
            overrides = [kv for kv in rest.split(",") if kv]
            r = run_config(a.ws, out / label, overrides)
            r.update({"label": label, "overrides": overrides, "load": os.getloadavg()[0]})
            rows.append(r)
            with open(out / "results.jsonl", "a") as fh:
                fh.write(json.dumps(r) + "\n")
            print(f"{label}: map CPU {r['map_cpu']:.1f} s (wall {r['map_wall']:.1f}), {r['iterations']} iterations, "
                  f"{r['renders']} renders, {r['gaussians']} Gaussians, held-out {r['psnr']:.2f} (min {r['psnr_min']:.2f}), "
                  f"PLY {r['psnr_ply']:.2f} (min {r['psnr_ply_min']:.2f}), load {r['load']:.1f}", flush=True)
    finally:
        if a.out is None:
            shutil.rmtree(out, ignore_errors=True)
    print(f"\n`bench/map_schedule.py {a.ws}`")
    print("| config | map CPU s | iterations | renders | Gaussians | s/keyframe | held-out PSNR (min) | PLY alone (min) | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} {' '.join(r['overrides'])} | {r['map_cpu']:.1f} | {r['iterations']} | {r['renders']} | "
              f"{r['gaussians']} | {r['s_per_keyframe']} | {r['psnr']:.2f} ({r['psnr_min']:.2f}) | "
              f"{r['psnr_ply']:.2f} ({r['psnr_ply_min']:.2f}) | {r['load']:.1f} |")


if __name__ == "__main__":
    main()
