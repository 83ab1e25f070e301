"""Benchmark: loop closure on out-and-back revisits, on and off, with and without a drifting flow.

    python bench/loop.py [--size 160x128] [--frames 120] [--seeds 0 1 2] [--scenes room office corridor]
                         [--bias 0.2]

Each revisit (``tomgs_recon.simulate``, motion ``revisit``: the path ends where it started) is
tracked with the default tracker (loop closure on) and with ``TrackerConfig.loop.enabled`` off,
on the locally normalised NUC-corrected raw frames. The simulated sequences barely drift (the
backend's proximity edges close them already), so ``--bias B`` also runs every sequence with a
drifting odometry: each flow target shifted by B grid px along the direction of travel between
its two keyframes (a systematic flow bias that no local edge can see). Reports per variant the
ATE after Sim(3) alignment in % of the path (mean and worst), the end-point drift (distance of
the last camera centre from the first, in % of the estimated path; 0 for a perfect revisit),
loops kept and the process CPU time per frame.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from benchlib import markdown_table, tracker_input
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.tracking.flow_operator import FlowOperator
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence


def biased_step(bias: float):
    """FlowOperator.step with every target shifted by ``bias`` grid px along sign(j - i)."""
    step = FlowOperator.step

    def run(self, ii, jj, coords1):
        out = step(self, ii, jj, coords1)
        out.target[..., 0] += bias * torch.sign((jj - ii).to(out.target.dtype))[:, None, None]
        return out
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="160x128")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scenes", nargs="+", default=["room", "office", "corridor"])
    ap.add_argument("--bias", type=float, default=0.0, help="also run with this flow bias (grid px)")
    args = ap.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    biases = [0.0] + ([args.bias] if args.bias else [])
    rows = []
    original = FlowOperator.step
    for scene, seed in ((sc, sd) for sc in args.scenes for sd in args.seeds):
        seq = simulate_sequence(SimConfig(frames=args.frames, width=W, height=H, seed=seed, scene=scene,
                                          motion="revisit"))
        local, full = tracker_input(seq)
        for bias in biases:
            FlowOperator.step = biased_step(bias) if bias else original
            for loops in (True, False):
                cfg = TrackerConfig()
                cfg.loop.enabled = loops
                c = time.process_time()
                res = track_sequence(local, seq.camera, seq.timestamps, seq.frozen, None, None, cfg)
                cpu = (time.process_time() - c) / len(local)
                T_wc = camera_to_world(res.T_cw)
                pct = 100 * ate(T_wc[:, :3, 3], seq.T_wc[:, :3, 3]).rmse / full
                cen = T_wc[:, :3, 3]
                end = 100 * float(np.linalg.norm(cen[-1] - cen[0]) / np.linalg.norm(np.diff(cen, axis=0), axis=1).sum())
                n = len(res.figures["loops"])
                rows.append((bias, loops, pct, end, n, cpu))
                print(f"{scene:8s} seed {seed} bias {bias:.2f} loops {'on ' if loops else 'off'} ATE {pct:.2f} % of "
                      f"{full:.2f} m, end-point drift {end:.2f} %, {n} loops, {cpu:.3f} CPU s/frame", flush=True)
        FlowOperator.step = original
    table = []
    for bias, loops in ((b, lp) for b in biases for lp in (True, False)):
        r = np.array([x[2:] for x in rows if x[0] == bias and x[1] == loops])
        table.append([f"{bias:.2f}", "on" if loops else "off", str(len(r)), f"{r[:, 0].mean():.2f} %",
                      f"{r[:, 0].max():.2f} %", f"{r[:, 1].mean():.2f} %", f"{r[:, 1].max():.2f} %",
                      f"{r[:, 2].mean():.1f}", f"{r[:, 3].mean():.3f}"])
    print(markdown_table(f"Loop closure on revisits ({W}x{H}, {args.frames} frames, scenes {' '.join(args.scenes)}, "
                         f"seeds {' '.join(map(str, args.seeds))})",
                         ["flow bias (grid px)", "loop closure", "runs", "ATE % of path: mean", "worst",
                          "end-point drift: mean", "worst", "loops (mean)", "CPU s/frame (mean)"], table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
