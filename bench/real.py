"""Benchmark: the whole pipeline on a real recording, posing methods side by side.

    python bench/real.py DATA [--methods flow,sfm,auto] [--no-calib] [--out DIR]

DATA is a sequence folder (``thermal/``, ``times.txt``, optionally ``calib.yaml``), e.g. the
Thermitage DUNR photo survey (45 radiometric TIFFs, 640x512, 4.6-6 s apart). For each posing
method (``tomgs track --method``) the same ingest + enhance workspace is copied and
track -> map -> render -> eval is run with the stage defaults (as ``tomgs run`` does). Printed per
method: frames posed (registered fraction), held-out views and PSNR/SSIM (every 5th frame, never
trained on), mapping keyframes/Gaussians and the seconds of each stage plus the total (ingest and
enhance counted once, in every total). ``auto`` records the method it chose and why; when that is a
method already run, its row repeats that run (the work is identical) and says so.
A rerun with the same ``--out`` reuses the stages that are up to date (their recorded seconds).
``--no-calib`` copies ``thermal/`` and ``times.txt`` without the calibration file, so ingest
self-calibrates; the estimated focal length is printed against the file's when DATA has one.
Timings on a shared machine are noisy.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from tomgs_formats.calibration import find_calibration, read_calibration
from tomgs_formats.frames import read_camera_original
from tomgs_formats.manifest import Manifest
from tomgs_formats.workspace import Workspace
from tomgs_recon.errors import TomgsError
from tomgs_recon.stages.pipeline import make_config, stage_module


def _run(ws: Workspace, name: str, **over):
    """(figures, seconds) of a stage; a stage already up to date (a rerun with the same --out) is
    not redone and reports the seconds its manifest recorded."""
    t0 = time.perf_counter()
    res = stage_module(name).run(ws, make_config(name, **over))
    if res.skipped:
        return res.figures, float((Manifest(ws).stage(name) or {}).get("seconds") or 0.0)
    return res.figures, time.perf_counter() - t0


def _prepare(data: Path, no_calib: bool, tmp: Path) -> tuple[Path, float | None]:
    cal = find_calibration(data)
    f_file = None
    if cal is not None:
        c = read_calibration(cal)
        f_file = c.fx
    if not no_calib:
        return data, f_file
    src = tmp / "input"
    src.mkdir()
    for name in ("thermal", "times.txt"):
        p = data / name
        if p.is_dir():
            shutil.copytree(p, src / name)
        elif p.is_file():
            shutil.copy2(p, src / name)
    return src, f_file


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--methods", default="flow,sfm,auto")
    ap.add_argument("--no-calib", action="store_true", help="hide the calibration file: ingest self-calibrates")
    ap.add_argument("--out", type=Path, default=None, help="keep the workspaces here (default: a temp folder)")
    a = ap.parse_args(argv)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    root = a.out or Path(tempfile.mkdtemp(prefix="tomgs-bench-real-"))
    root.mkdir(parents=True, exist_ok=True)
    inp, f_file = _prepare(a.data, a.no_calib, root)
    base = Workspace(root / "ws_base")
    ing, t_ing = _run(base, "ingest", input=str(inp))
    enh, t_enh = _run(base, "enhance")
    _run(base, "depth", model="none")
    print(f"input {a.data} ({ing['frames']} frames {ing['input_size']} -> {ing['size']}); ingest {t_ing:.1f} s, "
          f"enhance {t_enh:.1f} s")
    if "calibration" in ing:
        cam = read_camera_original(base)["self_calibration"]
        err = f", {100 * (cam['focal_px'] / f_file - 1):+.2f} % vs the calibration file's {f_file:.1f} px" \
            if f_file else ""
        print(f"self-calibration: {ing['calibration']}{err}")
    rows, done = [], {}
    for m in methods:
        ws = Workspace(root / f"ws_{m}")
        if not ws.root.exists():
            shutil.copytree(base.root, ws.root)
        row = {"method": m, "ingest_s": t_ing + t_enh}
        try:
            tr, row["track_s"] = _run(ws, "track", method=m)
            used = tr.get("method", m)
            row["used"] = used + (f" ({tr['method_reason']})" if tr.get("method_reason") and m == "auto" else "")
            if m == "auto" and used in done:
                rows.append({**done[used], "method": m, "used": row["used"] + f"; same run as {used}"})
                continue
            n = tr.get("frames", ing["frames"])
            row["registered"] = tr.get("registered", n - tr.get("failed_frames", 0))
            row["fraction"] = row["registered"] / n
            mp, row["map_s"] = _run(ws, "map")
            row["keyframes"], row["gaussians"] = mp.get("keyframes_used"), mp.get("gaussians")
            rd, row["render_s"] = _run(ws, "render")
            ev, row["eval_s"] = _run(ws, "eval")
            row["views"], row["psnr"], row["ssim"] = rd.get("views"), ev.get("psnr"), ev.get("ssim")
        except TomgsError as e:
            row["error"] = str(e).splitlines()[0][:120]
        row["total_s"] = sum(row.get(k, 0.0) for k in ("ingest_s", "track_s", "map_s", "render_s", "eval_s"))
        rows.append(row)
        done[m] = row
        print(json.dumps(row, default=float), flush=True)
    print()
    hdr = f"{'method':8} {'posed':>9} {'held-out':>8} {'PSNR':>6} {'SSIM':>6} {'map kf':>6} {'gauss':>7} " \
          f"{'track s':>7} {'map s':>6} {'total s':>7}  notes"
    print(hdr)
    for r in rows:
        posed = f"{r['registered']}/{ing['frames']}" if "registered" in r else "-"
        f = lambda k, fmt: (fmt % r[k]) if r.get(k) is not None else "-"  # noqa: E731
        print(f"{r['method']:8} {posed:>9} {f('views', '%d'):>8} {f('psnr', '%.2f'):>6} {f('ssim', '%.3f'):>6} "
              f"{f('keyframes', '%d'):>6} {f('gaussians', '%d'):>7} {f('track_s', '%.0f'):>7} "
              f"{f('map_s', '%.0f'):>6} {f('total_s', '%.0f'):>7}  {r.get('used', '')} {r.get('error', '')}")
    print(f"\nworkspaces in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
