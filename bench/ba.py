"""Global-BA pose system benchmark: dense against block-sparse assembly on a long band graph.

    python bench/ba.py [--keyframes 600] [--neighbours 3] [--grid 40x32] [--iters 2]

A synthetic sideways walk of K keyframes (1/8-grid disparities of a smooth surface), each joined to
its ``--neighbours`` neighbours on each side, targets the exact reprojections plus 0.01 grid px;
``ba.dense_ba`` moves every pose but the first. Each variant runs in its own subprocess, so the
peak-RSS growth (``ru_maxrss`` after minus before the call) is that variant's alone: "dense" raises
``BAOptions.sparse_threshold`` above K (the dense (6P)^2 system and its Cholesky), "block-sparse"
keeps the default (the non-zero 6x6 blocks only, scipy's sparse LU above 150 free poses). Prints
CPU seconds, peak-RSS growth and the largest pose difference between the two.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

_CHILD = r"""
import json, resource, sys, time
import numpy as np, torch
from tomgs_recon.geometry.lie import se3_exp
from tomgs_recon.tracking.ba import BAOptions, dense_ba
from tomgs_recon.tracking.projective import projective_transform
K, nb, W, H, iters, threshold = (int(v) for v in sys.argv[1:7])
intr = torch.tensor([W * 1.0, W * 1.0, W / 2, H / 2], dtype=torch.float64)
xi = torch.zeros(K, 6, dtype=torch.float64)
xi[:, 0] = torch.linspace(0, 0.02 * K, K)
xi[:, 4] = torch.linspace(0, 0.002 * K, K)
poses = se3_exp(xi)
yy, xx = torch.meshgrid(torch.linspace(-1, 1, H, dtype=torch.float64),
                        torch.linspace(-1, 1, W, dtype=torch.float64), indexing="ij")
disps = (1.0 / (2.0 + 0.6 * torch.sin(2 * xx) + 0.4 * yy)).expand(K, H, W).clone()
ii, jj = torch.meshgrid(torch.arange(K), torch.arange(K), indexing="ij")
m = ((ii - jj).abs() >= 1) & ((ii - jj).abs() <= nb)
ii, jj = ii[m], jj[m]
target, _ = projective_transform(poses, disps, intr, ii, jj)
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.process_time()
P, _, info = dense_ba(poses, disps, intr, target + 0.01, torch.ones_like(target), ii, jj, 1, K,
                      BAOptions(ba_iters=iters, sparse_threshold=threshold), eta=1e-6)
cpu = time.process_time() - t0
grow = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - r0) / 1024
print(json.dumps({"edges": int(len(ii)), "cpu_s": cpu, "rss_mb": grow, "solved": bool(info.solved),
                  "t": P[:, :3, 3].tolist()}))
"""


def _run(args, threshold: int) -> dict:
    w, h = (int(v) for v in args.grid.split("x"))
    out = subprocess.run([sys.executable, "-c", _CHILD, str(args.keyframes), str(args.neighbours), str(w), str(h),
                          str(args.iters), str(threshold)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--keyframes", type=int, default=600)
    ap.add_argument("--neighbours", type=int, default=3, help="edges to this many keyframes on each side")
    ap.add_argument("--grid", default="40x32", help="disparity grid WxH (1/8 of the working size)")
    ap.add_argument("--iters", type=int, default=2, help="Gauss-Newton iterations")
    args = ap.parse_args()
    rows = {"dense": _run(args, args.keyframes + 1), "block-sparse": _run(args, 150)}
    import numpy as np
    diff = float(np.abs(np.array(rows["dense"]["t"]) - np.array(rows["block-sparse"]["t"])).max())
    print(f"{args.keyframes} keyframes, {rows['dense']['edges']} edges, grid {args.grid}, {args.iters} iterations")
    print(f"{'pose system':<14}{'CPU s':>8}{'peak RSS growth MB':>20}{'solved':>8}")
    for name, r in rows.items():
        print(f"{name:<14}{r['cpu_s']:>8.2f}{r['rss_mb']:>20.0f}{str(r['solved']):>8}")
    print(f"largest keyframe position difference: {diff:.2e}")


if __name__ == "__main__":
    main()
