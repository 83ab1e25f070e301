"""Benchmark: tracking cases that find failures, the sparse-feature layer on and off.

    python bench/track_hard.py [--size 320x256] [--frames 120] [--seeds 0 1 2] [--cases pan ...]
    python bench/track_hard.py --cases "room smooth" "room aggressive"    # the usual sequences
    python bench/track_hard.py --seeds 0 1 2 3 4 5 6 7 8 --variants features   # worst case of 9
    python bench/track_hard.py --cases pan --scenes room office corridor       # 3 scenes x seeds
    python bench/track_hard.py --cases revisit --scenes room office corridor --frames 240 \
        --variants features "no loops"                                         # loop closure on / off

Cases (:data:`HARD_CASES`, simulated with ``tomgs_recon.simulate``): fast pans (yaw ~100 deg/s
with bursts to 300 deg/s at 30 fps), forward driving at 6 m/s along the corridor with a moving
object crossing the view, a moving object in the room, an out-and-back revisit of the office, and
a covered lens (frames 40-65 of 120 see a uniform scene through the sensor). Each seed is tracked
with the default tracker and with its sparse-feature layer off (no feature pose seeds, no keyframe
verification, no relocalisation; ``no_feature_layer``) and, with ``--variants "no loops"``,
without loop closure (``no_loop_closure``) in the same process, on the locally
normalised NUC-corrected raw frames (what ``tomgs track`` sees). Reports per case the mean and the
worst ATE of the main component after Sim(3) alignment in % of the whole path, the fraction of
frames in the main component (mean and worst), the most components, the slowest wall time per
frame and the mean process CPU time per frame (all threads; less sensitive to other jobs on a shared
machine than the wall time). ``--scenes`` replaces each case's scene (a case that needs its own
scene, the corridor drive, keeps it); ``--variants`` picks the trackers (``huber only``: without
the Student-t rigidity weights of the graph updates, ``ba.student_t_weights``; ``count verify``:
keyframe candidates verified by their descriptor-match count alone, without the dense-flow
agreement of ``features.count_along_flow``; ``warp start``: new keyframes start from the newest
keyframe's disparity map carried to them, ``projective.warp_disparity``, not a constant; ``rotation start`` /
``rotation first``: a new keyframe's rotation fitted to the motion filter's flow first, then, for the
latter, disparity-only updates and its camera centre held for its first updates, ``tracking/motion_start.py``;
``wide t scale``: the rigidity weights' residual scale floored at 0.3 grid px instead of 0.1).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchlib import markdown_table, tracker_input
from tomgs_recon.errors import TrackingFailure
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence

HARD_CASES = {   # name: SimConfig overrides (blank given for 120 frames, scaled to --frames)
    "pan": dict(scene="room", motion="pan"),
    "drive+object": dict(scene="corridor", motion="drive", moving_object=True),
    "room+object": dict(scene="room", motion="smooth", moving_object=True),
    "revisit": dict(scene="office", motion="revisit"),
    "covered lens": dict(scene="office", motion="smooth", blank=(40, 26)),
}
BASE_CASES = {   # the usual bench sequences, for the time per frame and for regressions
    "room smooth": dict(scene="room", motion="smooth"),
    "room aggressive": dict(scene="room", motion="aggressive"),
}
CASES = {**HARD_CASES, **BASE_CASES}


def no_feature_layer() -> TrackerConfig:
    """The tracker without its sparse-feature layer."""
    cfg = TrackerConfig()
    cfg.frontend.feature_seed = False
    cfg.frontend.link_keyframes = 0
    cfg.frontend.verify_ratio = 0.0
    cfg.loop.enabled = False       # loop closure verifies with the same features
    return cfg


def huber_only() -> TrackerConfig:
    """The tracker without the rigidity weights of its graph updates (Huber kernel alone)."""
    cfg = TrackerConfig()
    cfg.frontend.ba.outlier_dof = 0.0
    cfg.backend.ba.outlier_dof = 0.0
    return cfg


def no_loop_closure() -> TrackerConfig:
    """The default tracker without loop closure (tracking/loop_closure.py)."""
    cfg = TrackerConfig()
    cfg.loop.enabled = False
    return cfg


def count_verify() -> TrackerConfig:
    """The keyframe verification by match count alone, without the dense-flow agreement that
    verifies a candidate short of the count (``FrontendConfig.verify_flow_matches``)."""
    cfg = TrackerConfig()
    cfg.frontend.verify_flow_matches = 0
    return cfg


def warp_start() -> TrackerConfig:
    """New keyframes start from the newest keyframe's disparity map carried to their pose guess instead
    of its median everywhere (``FrontendConfig.warp_disparity``)."""
    cfg = TrackerConfig()
    cfg.frontend.warp_disparity = True
    return cfg


def rotation_start() -> TrackerConfig:
    """A new keyframe's first guess has its rotation fitted to the motion filter's flow, the motion
    model's camera centre held (``FrontendConfig.rotation_start``, motion_start.rotation_pose)."""
    cfg = TrackerConfig()
    cfg.frontend.rotation_start = True
    return cfg


def rotation_first() -> TrackerConfig:
    """``rotation_start``, then two updates of the disparities alone and the new keyframe's camera centre
    held through its next three updates (``FrontendConfig.depth_first``, ``hold_centre``)."""
    cfg = rotation_start()
    cfg.frontend.depth_first = 2
    cfg.frontend.hold_centre = 3
    return cfg


def wide_t_scale() -> TrackerConfig:
    """The rigidity weights with their per-edge residual scale floored at 0.3 grid px instead of 0.1
    (``BAOptions.outlier_min_scale``): a cell of a well-fitting edge keeps most of its weight up to
    ~1 grid px, while the moving box's residuals of several grid px still lose theirs."""
    cfg = TrackerConfig()
    cfg.frontend.ba.outlier_min_scale = 0.3
    cfg.backend.ba.outlier_min_scale = 0.3
    return cfg


VARIANTS = {"features": TrackerConfig, "no features": no_feature_layer, "huber only": huber_only,
            "no loops": no_loop_closure, "count verify": count_verify, "warp start": warp_start,
            "rotation start": rotation_start, "rotation first": rotation_first,
            "wide t scale": wide_t_scale}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cases", nargs="+", default=list(HARD_CASES), choices=list(CASES),
                    help="default: the hard cases; 'room smooth' and 'room aggressive' are the usual bench")
    ap.add_argument("--scenes", nargs="+", default=None, choices=["room", "office", "corridor"],
                    help="run each case in each of these scenes (default: the case's own scene)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    rows = []
    for name in args.cases:
        own = CASES[name]
        scenes = [own["scene"]] if args.scenes is None or own.get("motion") == "drive" else args.scenes
        for scene, seed in ((sc, sd) for sc in scenes for sd in args.seeds):
            over = {**own, "scene": scene}
            kw = dict(frames=args.frames, width=W, height=H, seed=seed, **over)
            if "blank" in over:
                kw["blank"] = tuple(int(v * args.frames / 120) for v in over["blank"])
            seq = simulate_sequence(SimConfig(**kw))
            local, full = tracker_input(seq)
            for variant in args.variants:
                cfg = VARIANTS[variant]()
                t, c = time.perf_counter(), time.process_time()
                try:
                    res = track_sequence(local, seq.camera, seq.timestamps, seq.frozen, None, None, cfg)
                except TrackingFailure as e:
                    print(f"{name:13s} {scene:8s} seed {seed} {variant:11s} tracking failed: {e}", flush=True)
                    rows.append((name, variant, seed, float("nan"), 0.0, 0, (time.perf_counter() - t) / len(local),
                                 (time.process_time() - c) / len(local)))
                    continue
                dt = (time.perf_counter() - t) / len(local)
                cpu = (time.process_time() - c) / len(local)
                main_c = res.frame_component == 0
                a = ate(camera_to_world(res.T_cw)[main_c, :3, 3], seq.T_wc[main_c, :3, 3])
                pct = 100 * a.rmse / full
                rows.append((name, variant, seed, pct, float(main_c.mean()), res.figures["components"], dt, cpu))
                print(f"{name:13s} {scene:8s} seed {seed} {variant:11s} ATE {pct:.2f} % of {full:.2f} m, main component "
                      f"{100 * main_c.mean():.0f} % of frames, {res.figures['components']} comp., restarts "
                      f"{res.figures['restarts']}, links {len(res.figures['links'])}, loops "
                      f"{len(res.figures['loops'])}, {dt:.3f} s/frame ({cpu:.3f} CPU)",
                      flush=True)
    where = f", scenes {' '.join(args.scenes)}" if args.scenes else ""
    table = []
    for name, variant in ((n, v) for n in args.cases for v in args.variants):
        r = [x for x in rows if x[0] == name and x[1] == variant]
        pct = np.array([x[3] for x in r])
        worst = "failed" if np.isnan(pct).any() else f"{pct.max():.2f} %"
        mean = f"{np.nanmean(pct):.2f} %" if np.isfinite(pct).any() else "-"
        table.append([name, variant, str(len(r)), mean, worst, f"{100 * np.mean([x[4] for x in r]):.0f} %",
                      f"{100 * min(x[4] for x in r):.0f} %", str(max(x[5] for x in r)),
                      f"{max(x[6] for x in r):.3f}", f"{np.mean([x[7] for x in r]):.3f}"])
    print(markdown_table(f"Hard cases ({W}x{H}, {args.frames} frames, seeds {' '.join(map(str, args.seeds))}{where})",
                         ["case", "tracker", "runs", "ATE % of path: mean", "worst", "main component: mean", "worst",
                          "components (max)", "s/frame (max)", "CPU s/frame (mean)"], table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
