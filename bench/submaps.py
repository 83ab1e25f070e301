"""One map against submaps on the same tracked workspace, side by side.

    python bench/submaps.py WS [--submaps 2] [--keep DIR] [-- extra `tomgs map` options]

WS is a workspace after ``tomgs track`` (e.g. ``tomgs simulate seq --frames 200 --size 320x256
--scene office`` then ingest, enhance, depth, track). It is copied twice into a temporary folder
(without its map, render and eval outputs); each copy runs ``tomgs map`` (once plain, once with
``--submaps N``), ``tomgs render`` and ``tomgs eval`` in child processes of this venv's Python with
this tree first on the path. Printed per run: held-out PSNR mean and worst view, the PLY-alone
PSNR, Gaussians, the map stage's wall and CPU seconds, and the map process's peak resident memory.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# runs the CLI and leaves its own peak RSS (KiB on Linux) in the file $TOMGS_BENCH_RSS
RUNNER = ("import os, sys, resource\nfrom tomgs_cli.app import main\nsys.argv = ['tomgs'] + sys.argv[1:]\n"
          "try:\n    main()\nfinally:\n    open(os.environ['TOMGS_BENCH_RSS'], 'w').write("
          "str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))\n")
OUTPUTS = ("map", "proxy_depth", "renders", "eval", "mesh")


def _tomgs(args: list[str], rss_file: Path) -> tuple[float, float, int]:
    """(wall s, CPU s, peak RSS MiB) of one ``tomgs`` command."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), TOMGS_BENCH_RSS=str(rss_file))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", RUNNER, *args], env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"tomgs {' '.join(args)} failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, int(rss_file.read_text()) // 1024


def _run(src: Path, ws: Path, map_args: list[str]) -> dict:
    shutil.copytree(src, ws, ignore=shutil.ignore_patterns(*OUTPUTS))
    rss = ws.parent / f"{ws.name}.rss"
    wall, cpu, peak = _tomgs(["map", str(ws), *map_args], rss)
    _tomgs(["render", str(ws)], rss)
    _tomgs(["eval", str(ws)], rss)
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    mf = json.loads((ws / "manifest.json").read_text())["stages"]["map"]["figures"]
    return {"psnr": m["psnr"], "psnr_min": m["psnr_min"], "psnr_ply": m.get("psnr_ply"), "views": m["n_renders"],
            "gaussians": mf["gaussians"], "submaps": mf.get("submaps", 1), "per_submap": mf.get("submap_gaussians"),
            "map_wall_s": wall, "map_cpu_s": cpu, "peak_mib": peak, "mapping_views": mf["keyframes_used"] + mf["support_views"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ws", type=Path, help="a tracked workspace (after `tomgs track`)")
    ap.add_argument("--submaps", default="2", help="the submap run's --submaps (N or auto)")
    ap.add_argument("--keep", type=Path, help="keep both workspaces in this folder (new)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    a = ap.parse_args(argv[:cut])
    a.map_args = argv[cut + 1:]   # extra `tomgs map` options for both runs
    tmp = Path(tempfile.mkdtemp(prefix="tomgs-bench-submaps-"))
    out = a.keep or tmp
    out.mkdir(parents=True, exist_ok=True)
    try:
        rows = {"one map": _run(a.ws, out / "single", a.map_args),
                f"--submaps {a.submaps}": _run(a.ws, out / "submaps", ["--submaps", a.submaps, *a.map_args])}
    finally:
        if a.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (2 cores)")
    print("| run | submaps | held-out PSNR mean | worst view | PLY alone | views | mapping views | Gaussians "
          "| map wall s | map CPU s | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        ply = f"{r['psnr_ply']:.2f}" if isinstance(r["psnr_ply"], float) else "-"
        per = f" ({' + '.join(map(str, r['per_submap']))})" if r["per_submap"] else ""
        print(f"| {name} | {r['submaps']} | {r['psnr']:.2f} | {r['psnr_min']:.2f} | {ply} | {r['views']} | "
              f"{r['mapping_views']} | {r['gaussians']}{per} | {r['map_wall_s']:.1f} | {r['map_cpu_s']:.1f} | "
              f"{r['peak_mib']} |")


if __name__ == "__main__":
    main()
