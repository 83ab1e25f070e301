"""Benchmark: how each stage's cost grows with the sequence length.

    python bench/scale.py [--frames 250,1000,4000] [--size 160x128] [--input-size WxH]
                          [--skip-map] [--map-budget N] [--scene office] [--seed 0]
                          [--out DIR] [--json FILE] [--keep] [--reuse] [--retained]

For each frame count: ``tomgs simulate`` renders a ``loop`` walk (a closed lap of the office
repeated every 24 s, so long sequences revisit their views) at ``--input-size`` (default: the
working size), then ingest -> enhance -> depth (the simulator's prior, ``--model external``) ->
track -> map run one after the other, each as its own ``tomgs <stage>`` subprocess. Per stage it
prints the wall time, the CPU time (user + system: what a shared machine's load does not
inflate), the time per frame, the peak resident memory of that subprocess
(``os.wait4``'s ``ru_maxrss``: the process and everything it waited for) and, for track and map,
the keyframes; then, per stage, the growth exponents: the log-log slopes of time and of peak
memory against frames (1 = linear, 0 = constant), the memory slope in MB per 1000 frames and
the peak memory extrapolated linearly from the two longest runs to 10^4 frames.

``--size`` is the working size (``tomgs ingest --resize``); the default 160x128 lets 4000 frames
finish on 2 shared cores. ``--map-budget N`` passes ``--iterations N`` (optimisation iterations
per new keyframe, ``MapConfig.iters_per_keyframe``) to ``tomgs map`` and the table says so.
``--json`` merges the rows into a file (by frame count and sizes), so runs of different lengths
can be made one at a time and tabulated together. For track it also prints the memory slope per
keyframe and the peak extrapolated to the keyframes of 10^4 frames.

``--reuse`` (with ``--out``) tracks (and maps) again a workspace kept there that is through depth,
e.g. to compare two versions of the tracker on the same frames. ``--retained`` runs track
in-process (same work as ``tomgs track``) and records the array bytes the tracker holds after its
frontend and after the global BA, by owner (operator per-frame / per-edge state, graph
measurements, frontend images): what grows per keyframe, separate from the interpreter's and the
libraries' fixed memory.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tomgs_formats.keyframes import read_keyframes
from tomgs_formats.manifest import Manifest
from tomgs_formats.workspace import Workspace

STAGES = ("ingest", "enhance", "depth", "track", "map")
_MAIN = "import sys; from tomgs_cli.app import main; sys.argv[0] = 'tomgs'; sys.exit(main())"


def tomgs(args: list[str], log: Path, probe: bool = False) -> tuple[float, float, float]:
    """Run ``tomgs ARGS`` as a subprocess: (wall seconds, peak resident memory in MB, CPU seconds:
    user + system of the process and its children, what a loaded machine does not inflate). Its
    output goes to ``log``; a failure stops the benchmark with the log's tail."""
    t0 = time.perf_counter()
    with open(log, "ab") as out:
        out.write(("$ tomgs " + " ".join(args) + "\n").encode())
        out.flush()
        cmd = [sys.executable, __file__, *args] if probe else [sys.executable, "-c", _MAIN, *args]
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = log.read_text(errors="replace").splitlines()[-15:]
        sys.exit(f"tomgs {' '.join(args)} failed (exit {proc.returncode}):\n" + "\n".join(tail))
    return wall, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime   # ru_maxrss: kilobytes


def run_one(n: int, args, root: Path) -> dict:
    """Simulate ``n`` frames and run every stage on them; one row of figures per stage."""
    seq, ws = root / f"seq_{n}", root / f"ws_{n}"
    log = root / f"log_{n}.txt"
    size = args.input_size or args.size
    rows: dict[str, dict] = {}
    reuse = args.reuse and ws.is_dir() and Manifest(Workspace(ws)).stage("depth") is not None
    if not reuse:
        wall, rss, cpu = tomgs(["simulate", str(seq), "--scene", args.scene, "--motion", "loop", "--frames",
                                str(n), "--size", size, "--seed", str(args.seed), "--depth-every", str(10 ** 9)],
                               log)
        rows["simulate"] = {"s": wall, "rss_mb": rss, "cpu_s": cpu}
    cmds = {
        "ingest": ["ingest", str(seq), str(ws), "--resize", args.size],
        "enhance": ["enhance", str(ws)],
        "depth": ["depth", str(ws), "--model", "external", "--from", str(seq / "prior")],
        "track": ["track", str(ws)],
        "map": ["map", str(ws)] + (["--iterations", str(args.map_budget)] if args.map_budget else []),
    }
    if args.retained:
        cmds["track"] = ["--retained-probe", str(ws), str(root / f"retained_{n}.json")]
    for stage in STAGES:
        if (stage == "map" and args.skip_map) or (reuse and stage in ("ingest", "enhance", "depth")):
            continue
        wall, rss, cpu = tomgs(cmds[stage], log, probe=stage == "track" and args.retained)
        rows[stage] = {"s": wall, "rss_mb": rss, "cpu_s": cpu}
        if stage == "track" and args.retained:
            rows[stage]["retained"] = json.loads((root / f"retained_{n}.json").read_text())
        print(f"  {n} frames {stage}: {wall:.1f} s wall, {cpu:.1f} s CPU, {rss:.0f} MB", flush=True)
    w = Workspace(ws)
    rows["track"]["keyframes"] = len(read_keyframes(w).indices)
    print(f"  {n} frames: {rows['track']['keyframes']} keyframes", flush=True)
    if "map" in rows:
        figs = (Manifest(w).stage("map") or {}).get("figures", {})
        rows["map"]["keyframes"] = figs.get("keyframes_used")
        rows["map"]["views"] = (figs.get("keyframes_used") or 0) + (figs.get("support_views") or 0)
    if not args.keep:
        shutil.rmtree(seq, ignore_errors=True)
        shutil.rmtree(ws, ignore_errors=True)
    return {"frames": n, "size": args.size, "input_size": size, "map_budget": args.map_budget,
            "stages": rows}


def _held(objs, seen: dict) -> int:
    """Bytes of the arrays (numpy base buffers, torch storages) reachable through dicts, lists
    and tuples from ``objs``, each buffer counted once across calls sharing ``seen``."""
    total, todo = 0, [objs]
    while todo:
        o = todo.pop()
        if isinstance(o, np.ndarray):
            while isinstance(o.base, np.ndarray):
                o = o.base
            if id(o) not in seen:
                seen[id(o)] = o
                total += o.nbytes
        elif isinstance(o, dict):
            todo.extend(o.values())
        elif isinstance(o, (list, tuple)):
            todo.extend(o)
        elif type(o).__name__ == "Tensor":
            st = o.untyped_storage()
            if (st.data_ptr(), st.nbytes()) not in seen:
                seen[(st.data_ptr(), st.nbytes())] = o
                total += st.nbytes()
        elif type(o).__name__ == "Features":
            todo.append(vars(o))
    return total


def retained(graph, fe) -> dict:
    """MB of array data the tracker holds, by owner: the operator's per-frame and per-edge state,
    the graph's measurements and keyframe state, the frontend's keyframe images and features."""
    seen: dict = {}
    op = graph.op
    groups = {
        "operator frames": [getattr(op, a) for a in ("images", "inputs", "grads", "blurs", "_conf_in")
                            if hasattr(op, a)],
        "operator edges": [getattr(op, a) for a in ("cache", "flows") if hasattr(op, a)],
        "graph measurements": [graph.last_meas, graph.inactive],
        "graph state": [graph.poses, graph.disps, graph.prior],
        "frontend": [fe.images, fe._feats] if fe is not None else [],
    }
    out = {k: round(_held(v, seen) / 2 ** 20, 2) for k, v in groups.items()}
    out["total"] = round(sum(out.values()), 2)
    out.update(keyframes=graph.K, active_edges=len(graph.edges), inactive_edges=len(graph.inactive),
               operator_edges=len(op.cache), frontend_images=len(fe.images) if fe is not None else None,
               flow_calls=getattr(op, "flow_calls", None), flows_recomputed=getattr(op, "flow_recomputed", None))
    try:     # the process's resident memory now and its peak so far (Linux)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line[:5].lower() + "_mb"] = round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return out


def retained_probe(ws: str, out: str) -> None:
    """``tomgs track WS`` in this process, recording :func:`retained` after the frontend and after
    the global BA (the tracker's largest state: every backend edge measured) into ``out``."""
    import resource

    import tomgs_recon.tracking.tio as tio
    from tomgs_recon.stages import track as track_stage

    report: dict = {}
    fe_of: dict = {}
    run_frontend, global_ba = tio._run_frontend, tio.global_ba

    def frontend(graph, *a, **k):
        fe_of["fe"] = run_frontend(graph, *a, **k)
        report["after_frontend_mb"] = retained(graph, fe_of["fe"])
        return fe_of["fe"]

    def backend(graph, *a, **k):
        figs = global_ba(graph, *a, **k)
        report["after_backend_mb"] = retained(graph, fe_of.get("fe"))
        return figs

    tio._run_frontend, tio.global_ba = frontend, backend
    res = track_stage.run(ws, track_stage.TrackConfig(), force=True)
    report["figures"] = {k: res.figures.get(k) for k in ("keyframes", "edges", "flow_calls", "frontend_s", "loop_s",
                                                         "backend_s", "filler_s")}
    report["ru_maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    report["cpu_s"] = round(time.process_time(), 1)
    Path(out).write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


def slope(x, y) -> float:
    """Least-squares slope of log(y) against log(x) (the growth exponent)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.maximum(np.asarray(y, float), 1e-9))
    return float(np.polyfit(lx, ly, 1)[0]) if len(lx) >= 2 else float("nan")


def table(runs: list[dict]) -> str:
    runs = sorted(runs, key=lambda r: r["frames"])
    ns = [r["frames"] for r in runs]
    budget = {r["map_budget"] for r in runs if "map" in r["stages"]}
    lines = ["| stage | " + " | ".join(f"{n} frames: s wall / CPU (wall ms/frame), peak MB" for n in ns) +
             " | time exponent | memory exponent | MB per 1000 frames | peak MB at 10^4 frames (extrapolated) |",
             "|---|" + "---|" * (len(ns) + 4)]
    for stage in ("simulate",) + STAGES:
        have = [r for r in runs if stage in r["stages"]]
        if not have:
            continue
        cells = []
        for r in runs:
            st = r["stages"].get(stage)
            if st is None:
                cells.append("-")
                continue
            kf = f", {st['keyframes']} kf" if st.get("keyframes") is not None else ""
            vw = f" / {st['views']} views" if st.get("views") else ""
            cpu = f" / {st['cpu_s']:.1f} CPU" if st.get("cpu_s") is not None else ""
            cells.append(f"{st['s']:.1f}{cpu} ({1000 * st['s'] / r['frames']:.1f}), {st['rss_mb']:.0f}{kf}{vw}")
        x = [r["frames"] for r in have]
        t = [r["stages"][stage]["s"] for r in have]
        m = [r["stages"][stage]["rss_mb"] for r in have]
        per_k = (m[-1] - m[-2]) / (x[-1] - x[-2]) * 1000 if len(x) >= 2 else float("nan")
        at_1e4 = m[-1] + per_k * (1e4 - x[-1]) / 1000 if len(x) >= 2 else float("nan")
        name = stage if stage != "map" or budget == {None} else \
            f"map (reduced: --iterations {', '.join(str(b) for b in sorted(budget, key=str))})"
        if stage == "simulate":
            name = "(simulate, not a stage)"
        lines.append(f"| {name} | " + " | ".join(cells) +
                     f" | {slope(x, t):.2f} | {slope(x, m):.2f} | {per_k:.1f} | {at_1e4:.0f} |")
    kf = [(r["frames"], r["stages"]["track"]) for r in runs if "keyframes" in r["stages"].get("track", {})]
    if len(kf) >= 2:
        (n0, a), (n1, b) = kf[-2], kf[-1]
        per_kf = (b["rss_mb"] - a["rss_mb"]) / max(1, b["keyframes"] - a["keyframes"])
        kf_1e4 = b["keyframes"] * 1e4 / n1
        lines.append(f"\ntrack: {per_kf:.2f} MB per keyframe between {n0} and {n1} frames; at {n1 / b['keyframes']:.1f} "
                     f"frames per keyframe, 10^4 frames are ~{kf_1e4:.0f} keyframes: "
                     f"~{b['rss_mb'] + per_kf * (kf_1e4 - b['keyframes']):.0f} MB")
    for r in runs:
        ret = r["stages"].get("track", {}).get("retained")
        if ret:
            for when in ("after_frontend_mb", "after_backend_mb"):
                m = ret.get(when)
                if m:
                    parts = ", ".join(f"{k} {v}" for k, v in m.items() if isinstance(v, float))
                    lines.append(f"{r['frames']} frames, retained {when[:-3].replace('_', ' ')} ({m['keyframes']} kf, "
                                 f"{m['operator_edges']} operator edges): {parts} MB "
                                 f"({m['total'] / max(1, m['keyframes']):.3f} MB per keyframe)")
    return "\n".join(lines)


def merge(path: Path, runs: list[dict]) -> list[dict]:
    """Rows of ``path`` with ``runs`` added (replacing equal frame counts, sizes and budgets)."""
    old = json.loads(path.read_text()) if path.exists() else []
    key = lambda r: (r["frames"], r["size"], r["input_size"], r.get("map_budget"))  # noqa: E731
    merged = {key(r): r for r in old}
    merged.update({key(r): r for r in runs})
    path.write_text(json.dumps(list(merged.values()), indent=1))
    return list(merged.values())


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--retained-probe":
        return retained_probe(sys.argv[2], sys.argv[3])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="250,1000,4000", help="comma-separated frame counts")
    ap.add_argument("--size", default="160x128", help="working size WxH (tomgs ingest --resize)")
    ap.add_argument("--input-size", default=None, help="simulated input size WxH (default: --size)")
    ap.add_argument("--scene", default="office", help="room | office")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-map", action="store_true", help="stop after track")
    ap.add_argument("--map-budget", type=int, default=None,
                    help="tomgs map --iterations N (iterations per new keyframe; default: the stage's)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--json", default=None, help="merge the rows into this JSON file and tabulate all of them")
    ap.add_argument("--keep", action="store_true", help="keep the sequences and workspaces")
    ap.add_argument("--reuse", action="store_true",
                    help="with --out: a workspace already through depth there is tracked (and mapped) again")
    ap.add_argument("--retained", action="store_true",
                    help="track in-process and record the array bytes the tracker holds after its frontend and "
                         "after the global BA (retained_N.json in the work folder; the row's 'retained')")
    args = ap.parse_args()
    frames = [int(x) for x in args.frames.split(",") if x.strip()]
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tomgs-scale-"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"load before: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}", flush=True)
    runs = []
    for n in frames:     # each length is saved when done: a long run cut short keeps the others
        runs.append(run_one(n, args, root))
        if args.json:
            merged = merge(Path(args.json), runs[-1:])
    print(f"load after: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    if args.json:
        same = lambda r: (r["size"], r["input_size"]) == (args.size, args.input_size or args.size)  # noqa: E731
        runs = [r for r in merged if same(r)]
    print(table(runs))
    if not args.out:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
