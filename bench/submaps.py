"""One map against submaps on the same tracked workspace, side by side.

    python bench/submaps.py WS [--submaps 2] [--keep DIR] [-- extra `tomgs map` options]

WS is a workspace after ``tomgs track`` (e.g. ``tomgs simulate seq --frames 200 --size 320x256
--scene office`` then ingest, enhance, depth, track). It is copied twice into a temporary folder
(without its map, render and eval outputs); each copy runs ``tomgs map`` (once plain, once with
``--submaps N``), ``tomgs render`` and ``tomgs eval`` in child processes of this venv's Python with
this tree first on the path. Printed per run: held-out PSNR mean and worst view, the PLY-alone
PSNR, Gaussians, the map stage's wall and CPU seconds, the map process's peak resident memory, and
for the submap run the tone alignment (``train_log.json`` ``submap_tone``: per submap gain/offset,
per shared pair the RMS gray gap of the submaps rendered alone on their shared keyframes, before ->
after).

    python bench/submaps.py WS --merge-again DIR [-- the same extra options]

compares merges on identical submaps: DIR is a ``--keep`` folder of an earlier run (e.g. by a tree
with another merge). Its submap workspace is merged again in place (a submap's key includes the
workspace's path, so a copy would map them again): its evaluated state is first copied to
``DIR/submaps_earlier`` (the earlier row), then the merged map, renders and eval are removed and this
tree's ``tomgs map`` reuses the finished submaps (same inputs and options: same keys) and only
merges them, then renders and evaluates. Printed: the earlier run's rows and this one.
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


def _row(ws: Path, wall=None, cpu=None, peak=None) -> dict:
    """The figures of one evaluated workspace (timings as measured, None when not)."""
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    mf = json.loads((ws / "manifest.json").read_text())["stages"]["map"]["figures"]
    tone = json.loads((ws / "map" / "train_log.json").read_text()).get("submap_tone")
    return {"psnr": m["psnr"], "psnr_min": m["psnr_min"], "psnr_ply": m.get("psnr_ply"), "views": m["n_renders"],
            "gaussians": mf["gaussians"], "submaps": mf.get("submaps", 1), "per_submap": mf.get("submap_gaussians"),
            "map_wall_s": wall, "map_cpu_s": cpu, "peak_mib": peak, "tone": tone,
            "reused": mf.get("submaps_reused", 0), "mapping_views": mf["keyframes_used"] + mf["support_views"]}


def _run(src: Path, ws: Path, map_args: list[str]) -> dict:
    shutil.copytree(src, ws, ignore=shutil.ignore_patterns(*OUTPUTS))
    rss = ws.parent / f"{ws.name}.rss"
    wall, cpu, peak = _tomgs(["map", str(ws), *map_args], rss)
    _tomgs(["render", str(ws)], rss)
    _tomgs(["eval", str(ws)], rss)
    return _row(ws, wall, cpu, peak)


def _merge_again(prev: Path, submaps: str, map_args: list[str]) -> dict:
    ws, earlier = prev / "submaps", prev / "submaps_earlier"
    if not earlier.exists():
        shutil.copytree(ws, earlier, ignore=shutil.ignore_patterns("submaps"))   # the record, not the units
    rows = {"one map (earlier run)": _row(prev / "single"), f"--submaps {submaps} (earlier run)": _row(earlier)}
    for p in (ws / "map" / "splats.ply", ws / "renders", ws / "eval"):
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    rss = prev / "merged_again.rss"
    wall, cpu, peak = _tomgs(["map", str(ws), "--submaps", submaps, *map_args], rss)
    _tomgs(["render", str(ws)], rss)
    _tomgs(["eval", str(ws)], rss)
    rows[f"--submaps {submaps}, merged again by this tree"] = _row(ws, wall, cpu, peak)
    return rows


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _tone_lines(name: str, tone: dict | None) -> list[str]:
    if not tone:
        return [f"- {name}: no tone alignment recorded"]
    out = [f"- {name}: tone gain/offset per submap " + ", ".join(
        f"{g:.3f}/{o:+.3f}" for g, o in zip(tone["gain"], tone["offset"]))]
    if tone.get("refit"):
        r = tone["refit"]
        out.append(f"  - refit of the per-frame terms on the merged map: {r['frames']} frames, mean squared error "
                   f"{r['mse_before']:.6f} -> {r['mse_after']:.6f}")
    for p in tone["pairs"]:
        out.append(f"  - submaps {p['a']}-{p['b']}: {p['frames']} shared keyframes, {p['samples']} px, mean gray gap "
                   f"{p['mean_gap_before']:+.4f} -> {p['mean_gap_after']:+.4f}, RMS {p['rms_gap_before']:.4f} -> "
                   f"{p['rms_gap_after']:.4f}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ws", type=Path, help="a tracked workspace (after `tomgs track`)")
    ap.add_argument("--submaps", default="2", help="the submap run's --submaps (N or auto)")
    ap.add_argument("--keep", type=Path, help="keep both workspaces in this folder (new)")
    ap.add_argument("--merge-again", type=Path, help="a --keep folder of an earlier run: merge its finished "
                                                     "submaps again with this tree (no mapping; see above)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    a = ap.parse_args(argv[:cut])
    a.map_args = argv[cut + 1:]   # extra `tomgs map` options for both runs
    tmp = Path(tempfile.mkdtemp(prefix="tomgs-bench-submaps-"))
    out = a.keep or tmp
    out.mkdir(parents=True, exist_ok=True)
    try:
        if a.merge_again:
            rows = _merge_again(a.merge_again, a.submaps, a.map_args)
        else:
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
              f"{r['mapping_views']} | {r['gaussians']}{per} | {_fmt(r['map_wall_s'], '.1f')} | "
              f"{_fmt(r['map_cpu_s'], '.1f')} | {_fmt(r['peak_mib'], 'd')} |")
    print()
    for name, r in rows.items():
        if r["submaps"] > 1:
            print("\n".join(_tone_lines(f"{name} (submaps reused: {r['reused']})", r["tone"])))


if __name__ == "__main__":
    main()
