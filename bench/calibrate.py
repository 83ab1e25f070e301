"""Benchmark: self-calibration (focal length) on simulated sequences, the worst case and the mean.

    python bench/calibrate.py [--scenes room,office,corridor] [--seeds 0,1,2]
        [--motions smooth,aggressive] [--sizes 320x256,640x512] [--video-frames 240] [--fps 30]
        [--agc] [--no-distortion] [--fov-deg 45] [--max-frames 40] [--subset rotation|even]
        [--pool-frames 120] [--extreme-share 0.5] [--features both|local|clahe] [--tracks weak|always|off]

Each case is a simulated walk (``tomgs simulate``'s scenes and motions, radtan distortion rendered
in unless ``--no-distortion``) as a video of ``--video-frames`` frames at ``--fps``; self-calibration
sees what ingest gives it without a calibration file: the evenly strided candidates
(``candidate_frames``: ``--pool-frames`` for ``--subset rotation``, of which ``--max-frames`` are
chosen, ``--extreme-share`` of them at the extremes of the pan proxy; ``--max-frames`` for
``--subset even``; only those frames are rendered: the path is a function of time), 16-bit
counts, or with ``--agc`` 8-bit frames stretched each on its own (1/99 % percentiles, as an
automatic-gain camera writes them). The start is the ``--fov-deg`` guess (ingest's default 45 deg
for the simulator's 76 deg lens). Printed per case: the method (sfm or the guess), focal error
against the simulator's camera, frames registered, residual and seconds; then the worst case and
mean over the cases where SfM ran, and the number that fell back to the guess; the "rise" column is
the reprojection error's rise with the focal length held 5 % off the estimate (``weak`` below
``SelfCalibConfig.min_focal_rise_pct``), and the worst case is repeated over the unflagged cases.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time

import numpy as np

from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence
from tomgs_recon.tracking.self_calibration import SelfCalibConfig, candidate_frames, self_calibrate


def agc8(raw: np.ndarray) -> np.ndarray:
    """Per-frame 1/99 % percentile stretch to 8 bits (each frame on its own, like AGC video)."""
    f = raw.astype(np.float32)
    lo, hi = np.percentile(f, (1, 99))
    return np.clip((f - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).round().astype(np.uint8)


def case(scene: str, seed: int, motion: str, size: tuple[int, int], args) -> dict:
    cfg = SelfCalibConfig(fov_deg=args.fov_deg, max_frames=args.max_frames, subset=args.subset,
                          pool_frames=args.pool_frames, extreme_share=args.extreme_share, features=args.features,
                          tracks=args.tracks)
    m = len(candidate_frames(args.video_frames, cfg))
    # the candidates only, at the times they have in the video
    fps = args.fps * (m - 1) / max(args.video_frames - 1, 1)
    sim = simulate_sequence(SimConfig(scene=scene, motion=motion, frames=m, width=size[0], height=size[1],
                                      fps=fps, seed=seed, distortion=not args.no_distortion))
    frames = [agc8(r) for r in sim.raw] if args.agc else list(sim.raw)
    t0, c0 = time.perf_counter(), time.process_time()
    sc = self_calibrate(frames, None, cfg)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    err = 100.0 * (sc.focal / sim.camera.fx - 1.0)
    return {"scene": scene, "seed": seed, "motion": motion, "size": f"{size[0]}x{size[1]}", "method": sc.method,
            "focal": sc.focal, "true": sim.camera.fx, "err_pct": err, "registered": len(sc.registered),
            "used": len(sc.frames_used), "residual": sc.residual_px, "k1": sc.radial[0] if sc.radial else 0.0,
            "seconds": dt, "cpu_s": cpu,
            "reason": sc.reason, "estimator": f"{sc.method} ({sc.figures.get('features', '-')})",
            "rise": sc.figures.get("focal_rise_pct", float("nan")), "weak": sc.weak_focal,
            "sfm_err_pct": 100.0 * (sc.figures.get("sfm_focal_px", sc.focal) / sim.camera.fx - 1.0),
            "sfm_rise": sc.figures.get("sfm_focal_rise_pct", sc.figures.get("focal_rise_pct", float("nan"))),
            "tracks": sc.figures.get("tracks", 0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="room,office,corridor")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--motions", default="smooth,aggressive")
    ap.add_argument("--sizes", default="320x256,640x512")
    ap.add_argument("--video-frames", type=int, default=240)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--max-frames", type=int, default=40)
    ap.add_argument("--fov-deg", type=float, default=45.0)
    ap.add_argument("--subset", default=SelfCalibConfig.subset, choices=("even", "rotation"))
    ap.add_argument("--pool-frames", type=int, default=SelfCalibConfig.pool_frames)
    ap.add_argument("--extreme-share", type=float, default=SelfCalibConfig.extreme_share)
    ap.add_argument("--features", default="both", choices=("both", "local", "clahe"))
    ap.add_argument("--tracks", default=SelfCalibConfig.tracks, choices=("weak", "always", "off"))
    ap.add_argument("--agc", action="store_true")
    ap.add_argument("--no-distortion", action="store_true")
    args = ap.parse_args(argv)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    rows = []
    print("| scene | seed | motion | size | method | focal (px) | true | error | SfM alone (rise) | tracks | registered | "
          "residual | k1 | rise at 5 % off | s | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for scene, seed, motion, size in itertools.product(args.scenes.split(","), [int(s) for s in args.seeds.split(",")],
                                                       args.motions.split(","), sizes):
        r = case(scene, seed, motion, size, args)
        rows.append(r)
        note = f" ({r['reason']})" if r["reason"] else ""
        print(f"| {scene} | {seed} | {motion} | {r['size']} | {r['estimator']}{note} | {r['focal']:.1f} | "
              f"{r['true']:.1f} | {r['err_pct']:+.2f} % | {r['sfm_err_pct']:+.2f} % ({r['sfm_rise']:.2f} %) | {r['tracks']} | "
              f"{r['registered']}/{r['used']} | {r['residual']:.2f} | "
              f"{r['k1']:+.3f} | {r['rise']:.2f} %{' (weak)' if r['weak'] else ''} | {r['seconds']:.0f} | "
              f"{r['cpu_s']:.0f} |", flush=True)
    ok = [r for r in rows if r["method"] == "sfm"]
    errs = np.array([abs(r["err_pct"]) for r in rows])
    print(f"\n{len(ok)}/{len(rows)} self-calibrated (the rest fell back to the guess); |focal error| over all "
          f"cases: worst {errs.max():.2f} %, mean {errs.mean():.2f} %; within 2 %: {(errs <= 2).sum()}/{len(rows)}; "
          f"seconds mean {np.mean([r['seconds'] for r in rows]):.0f}, "
          f"CPU s mean {np.mean([r['cpu_s'] for r in rows]):.0f}")
    strong = [r for r in ok if not r["weak"]]
    if strong:
        e = np.array([abs(r["err_pct"]) for r in strong])
        print(f"not flagged weakly constrained: {len(strong)}/{len(ok)}, worst {e.max():.2f} %, within 2 %: "
              f"{(e <= 2).sum()}/{len(strong)}; flagged: "
              + ", ".join(f"{r['scene']} {r['seed']} {r['motion']} {r['err_pct']:+.2f} %" for r in ok if r["weak"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
