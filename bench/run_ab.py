"""End to end, old code against new: `tomgs run` of one input by two source trees, side by side.

    python bench/run_ab.py [INPUT] --baseline REV [--new REV] [--repeats 1] [--keep DIR]

INPUT defaults to the bundled sample (``samples/room_smooth``). ``--baseline`` is a git revision
of this repository (checked out into a temporary worktree, removed afterwards); the new code is
the working tree, or ``--new REV`` checked out the same way (so that edits made while the bench
runs cannot reach it). Each run is a fresh workspace in a temporary folder, run by this venv's Python
from the tree (its folder as the working directory, first on ``sys.path``); runs alternate (baseline, new, baseline, ...) so that a
change of machine load hits both. Printed per run: wall seconds, CPU seconds of the child process
(both cores' time summed; the reliable figure on a shared machine), the map stage's seconds and
Gaussians, held-out PSNR and the PLY-alone PSNR from ``eval/metrics.json``, ATE in % of the path.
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
RUNNER = "import sys; from tomgs_cli.app import main; sys.argv = ['tomgs'] + sys.argv[1:]; main()"


def _warm(tree: Path, inp: Path, ws: Path) -> None:
    """A 12-frame run at 80x64, untimed: fills the tree's numba cache (compiled per source file)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    subprocess.run([sys.executable, "-c", RUNNER, "run", str(inp), str(ws), "--frames", "0:12", "--resize", "80x64"],
                   env=env, cwd=tree, capture_output=True, text=True, check=False)


def _run(tree: Path, inp: Path, ws: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", RUNNER, "run", str(inp), str(ws)], env=env, cwd=tree,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if p.returncode != 0:
        raise SystemExit(f"tomgs run failed in {tree}:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    stages = json.loads((ws / "manifest.json").read_text())["stages"]
    mf = stages["map"].get("figures", {})
    return {"wall": wall, "cpu": cpu, "map_s": stages["map"].get("seconds"), "gaussians": mf.get("gaussians"),
            "iterations": mf.get("iterations"), "psnr": m.get("psnr"), "psnr_ply": m.get("psnr_ply"),
            "ate_pct": m.get("ate_rmse_percent_path"), "views": m.get("n_renders")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input", nargs="?", type=Path, default=ROOT / "samples" / "room_smooth")
    ap.add_argument("--baseline", required=True, help="git revision of the old code")
    ap.add_argument("--new", default=None, help="git revision of the new code (default: the working tree)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="keep the workspaces under this folder")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="tomgs-ab-"))
    old = tmp / "baseline-tree"
    new = tmp / "new-tree" if a.new else ROOT
    trees = [(old, a.baseline)] + ([(new, a.new)] if a.new else [])
    for tree, rev in trees:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), rev], check=True)
        for pkg, folder in (("tomgs_formats", "formats"), ("tomgs_cli", "cli")):
            (tree / pkg).symlink_to(folder)   # the editable install maps these names to ROOT's folders
    rows = []
    try:
        for name, tree in (("baseline", old), ("new", new)):
            _warm(tree, a.input.resolve(), tmp / f"warm-{name}")
        for r in range(a.repeats):
            for name, tree in (("baseline", old), ("new", new)):
                ws = (a.keep or tmp) / f"{name}-{r}"
                if ws.exists():
                    shutil.rmtree(ws)
                res = _run(tree, a.input.resolve(), ws)
                rows.append((name, res))
                print(f"{name:9s} run {r}: wall {res['wall']:6.1f} s, CPU {res['cpu']:6.1f} s, map {res['map_s']} s, "
                      f"{res['gaussians']} Gaussians, {res['iterations']} iterations, held-out PSNR {res['psnr']:.2f} dB, "
                      f"PLY alone {res['psnr_ply']:.2f} dB, ATE {res['ate_pct']:.2f} %", flush=True)
    finally:
        for tree, _ in trees:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        if a.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"\n`tomgs run {a.input}`: baseline {a.baseline} vs {a.new or 'the working tree'} "
          f"(load average at the end {os.getloadavg()[0]:.1f})")
    print("| code | wall s | CPU s | map s | Gaussians | held-out PSNR | PLY alone PSNR | ATE % |")
    print("|---|---|---|---|---|---|---|---|")
    for name, res in rows:
        print(f"| {name} | {res['wall']:.1f} | {res['cpu']:.1f} | {res['map_s']} | {res['gaussians']} | "
              f"{res['psnr']:.2f} | {res['psnr_ply']:.2f} | {res['ate_pct']:.2f} |")
    by = {n: [r for m, r in rows if m == n] for n in ("baseline", "new")}
    if by["baseline"] and by["new"]:
        mean = lambda rs, k: sum(r[k] for r in rs) / len(rs)  # noqa: E731
        print(f"speed-up: wall x{mean(by['baseline'], 'wall') / mean(by['new'], 'wall'):.2f}, "
              f"CPU x{mean(by['baseline'], 'cpu') / mean(by['new'], 'cpu'):.2f}; "
              f"held-out PSNR {mean(by['new'], 'psnr') - mean(by['baseline'], 'psnr'):+.2f} dB, "
              f"PLY alone {mean(by['new'], 'psnr_ply') - mean(by['baseline'], 'psnr_ply'):+.2f} dB")


if __name__ == "__main__":
    main()
