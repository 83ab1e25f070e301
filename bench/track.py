"""Benchmark: the TIO tracker (default ``flow`` operator) vs COLMAP on simulated sequences.

    python bench/track.py [--size 320x256] [--frames 120] [--motions smooth aggressive]
                          [--no-colmap] [--no-prior] [--no-nuc] [--seed S] [--write-results]
                          [--perturb drop|occlude|noise:FIRST:COUNT]
                          [--tracking-image local|enhanced|both] [--gain-jitter]
                          [--prior-bias A] [--prior-noise F] [--prior-shift S] [--paper-dso]
                          [--dso-variants coupled depth-only]

For each motion: simulate (``tomgs_recon.simulate``), apply the scene-based NUC and enhance
(Fieldscale) as ``tomgs enhance`` does by default (``--no-nuc`` skips the NUC), track without and
with the simulated depth prior (DSO layer), and run COLMAP (pycolmap: SIFT, sequential matching,
incremental mapping, known PINHOLE intrinsics, the largest model). Reports ATE RMSE after Sim(3)
Umeyama alignment (absolute and % of path length), fraction of frames posed, time per frame and
the median relative keyframe-depth error (after median scaling) with and without the prior.
The tracker sees the locally normalised image of the NUC-corrected raw frames
(``tracking/tracking_image.py``, what ``tomgs track`` uses by default) or, with
``--tracking-image enhanced``, the enhanced frames; ``both`` runs each in the same process.
``--gain-jitter`` gives every 8-bit frame a random gain 0.8-1.2 and offset +-20 gray levels (8-bit
AGC footage): the enhanced frames are jittered and the local image is made from them.
``--prior-bias/--prior-noise/--prior-shift`` make the simulated prior worse
(``simulate.sensor.corrupt_prior``: smooth shape error, pixel noise, a shift of either sign).
Targets: every frame posed, ATE <= 0.5 % (smooth) / 1 % (aggressive) of the path,
<= 0.2 s/frame on 2 cores, DSO lowering ATE or keyframe depth error.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tomgs_recon.enhance import enhance_sequence
from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
from tomgs_recon.errors import TrackingFailure
from tomgs_recon.evaluation.ate import ate
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.simulate.sensor import SensorConfig, corrupt_prior
from tomgs_recon.tracking.dso import DSOConfig
from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence
from tomgs_recon.tracking.tracking_image import tracking_images


DSO_VARIANTS = {"default": DSOConfig,
                "coupled": lambda: DSOConfig(depth_only=False),
                "depth-only": lambda: DSOConfig(depth_only=True)}


def kf_depth_error(res, seq) -> float:
    errs = []
    for k, f in enumerate(res.keyframes):
        d, gt = res.kf_depth[k], seq.depth[f]
        v = (d > 0) & (gt > 0)
        if v.sum() < 10:
            continue
        s = np.median(gt[v] / d[v])
        errs.append(np.median(np.abs(s * d[v] - gt[v]) / gt[v]))
    return float(np.median(errs)) if errs else float("nan")


def perturb(seq, images, spec: str):
    """Apply ``KIND:FIRST:COUNT`` to (sequence, enhanced frames): ``drop`` removes the frames
    (a gap), ``occlude`` replaces them by a smooth warm blob (a hand or a person in front of the
    lens), ``noise`` by Gaussian noise around 180 gray levels."""
    import dataclasses
    kind, first, count = spec.split(":")
    a, n = int(first), int(count)
    if kind == "drop":
        keep = np.r_[0:a, a + n:len(images)]
        per_frame = {f: getattr(seq, f)[keep] for f in ("raw", "depth", "T_wc", "timestamps", "prior_disp", "frozen")}
        return dataclasses.replace(seq, **per_frame), images[keep]
    if kind not in ("occlude", "noise"):
        raise SystemExit(f"--perturb: unknown kind {kind!r} (drop, occlude, noise)")
    rng = np.random.default_rng(0)
    images = images.copy()
    for i in range(a, min(a + n, len(images))):
        if kind == "noise":
            images[i] = np.clip(rng.normal(180, 6, images[i].shape), 0, 255).astype(np.uint8)
        else:
            b = cv2.GaussianBlur(rng.normal(0, 1, images[i].shape).astype(np.float32), (0, 0), 12)
            images[i] = np.clip(200 + 8 * b / b.std() + rng.normal(0, 2, images[i].shape), 0, 255).astype(np.uint8)
    return seq, images


def gain_jitter(images: np.ndarray, seed: int) -> np.ndarray:
    """Every 8-bit frame through its own gain U(0.8, 1.2) and offset U(-20, 20) gray levels,
    clipped to [0, 255] (AGC footage that restretches each frame)."""
    rng = np.random.default_rng(1000 + seed)
    g = rng.uniform(0.8, 1.2, len(images))
    o = rng.uniform(-20, 20, len(images))
    out = images.astype(np.float32) * g[:, None, None] + o[:, None, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def run_tracker(seq, images, prior: bool, label: str = "", paper_dso: bool = False,
                dso: DSOConfig | None = None) -> dict:
    t = time.perf_counter()
    cfg = TrackerConfig()
    if dso is not None:
        cfg.dso = dso
    if paper_dso:
        cfg.dso = DSOConfig.paper()
    try:
        res = track_sequence(images, seq.camera, seq.timestamps, seq.frozen,
                             seq.prior_disp if prior else None, None, cfg)
    except TrackingFailure as e:
        print(f"  {label}: tracking failed: {e}", flush=True)
        return {"ate": float("nan"), "ate_pct": float("nan"), "posed": 0.0,
                "s_per_frame": (time.perf_counter() - t) / len(images)}
    dt = time.perf_counter() - t
    a = ate(camera_to_world(res.T_cw)[:, :3, 3], seq.T_wc[:, :3, 3])
    if res.failures:
        print(f"  {label}: lost frames {res.figures['failure_ranges']}, restarts at {res.figures.get('restarts', [])}", flush=True)
    return {"ate": a.rmse, "ate_pct": a.rmse_percent_of_path, "posed": 1.0, "s_per_frame": dt / len(images),
            "keyframes": len(res.keyframes), "depth_err": kf_depth_error(res, seq),
            "failures": res.figures["failures"]}


def run_colmap(seq, images) -> dict:
    import pycolmap
    tmp = Path(tempfile.mkdtemp(prefix="tomgs-colmap-"))
    try:
        img_dir = tmp / "images"
        img_dir.mkdir()
        names = []
        for i, im in enumerate(images):
            n = f"{i:06d}.png"
            cv2.imwrite(str(img_dir / n), im)
            names.append(n)
        t = time.perf_counter()
        db = tmp / "db.db"
        cam = seq.camera
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = "PINHOLE"
        ro.camera_params = f"{cam.fx},{cam.fy},{cam.cx + 0.5},{cam.cy + 0.5}"
        eo = pycolmap.FeatureExtractionOptions()
        eo.num_threads = 2
        pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                                  extraction_options=eo, device=pycolmap.Device.cpu)
        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = 2
        pycolmap.match_sequential(db, matching_options=mo, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = 2
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(db, img_dir, tmp / "sparse", options=opts)
        dt = time.perf_counter() - t
        if not recs:
            return {"ate": float("nan"), "ate_pct": float("nan"), "posed": 0.0, "s_per_frame": dt / len(images)}
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        idx, pos = [], []
        for im in rec.images.values():
            if not im.has_pose:
                continue
            T_cw = np.eye(4)
            T_cw[:3, :4] = im.cam_from_world().matrix()
            idx.append(names.index(im.name))
            pos.append(invert_pose(T_cw)[:3, 3])
        order = np.argsort(idx)
        idx = np.asarray(idx)[order]
        pos = np.asarray(pos)[order]
        a = ate(pos, seq.T_wc[idx, :3, 3]) if len(idx) >= 3 else None
        full_path = float(np.linalg.norm(np.diff(seq.T_wc[:, :3, 3], axis=0), axis=1).sum())
        return {"ate": a.rmse if a else float("nan"),
                "ate_pct": 100 * a.rmse / full_path if a else float("nan"),
                "posed": len(idx) / len(images), "s_per_frame": dt / len(images)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--motions", nargs="+", default=["smooth", "aggressive"])
    ap.add_argument("--scene", default="room")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--no-prior", action="store_true")
    ap.add_argument("--perturb", default=None, metavar="KIND:FIRST:COUNT",
                    help="robustness: drop / occlude / noise COUNT frames from FIRST (e.g. drop:50:8)")
    ap.add_argument("--no-nuc", action="store_true", help="skip the scene-based NUC that `tomgs enhance` applies")
    ap.add_argument("--netd-mk", type=float, default=None,
                    help="sensor temporal noise (NETD, mK) [default: SensorConfig's, 50 mK; 116 = sessions 1-6]")
    ap.add_argument("--tracking-image", choices=["local", "enhanced", "both"], default="local",
                    help="what the tracker sees: the locally normalised raw frames (default, as `tomgs "
                         "track`), the enhanced frames, or both in turn")
    ap.add_argument("--gain-jitter", action="store_true",
                    help="random per-frame gain 0.8-1.2 and offset +-20 on the 8-bit frames (AGC)")
    ap.add_argument("--dso-variants", nargs="+", default=[next(iter(DSO_VARIANTS))], choices=list(DSO_VARIANTS),
                    help="DSO layers run with the prior (default: the tracker's own); 'coupled': the DSO step in "
                         "the pose updates, 'depth-only': the depths refined once the poses are final")
    ap.add_argument("--paper-dso", action="store_true",
                    help="also run the paper's DSO layer alone (DSOConfig.paper(): no fit weighting)")
    ap.add_argument("--prior-bias", type=float, default=0.0,
                    help="extra smooth multiplicative error of the prior (relative amplitude, e.g. 0.2)")
    ap.add_argument("--prior-noise", type=float, default=0.0,
                    help="extra prior noise as a fraction of the median disparity (e.g. 0.15)")
    ap.add_argument("--prior-shift", type=float, default=0.0,
                    help="extra prior shift as a fraction of the median disparity (negative: wrong sign)")
    ap.add_argument("--write-results", action="store_true", help="append the table to bench/RESULTS.md")
    args = ap.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    rows = []
    sensor = SensorConfig() if args.netd_mk is None else SensorConfig().with_netd(args.netd_mk)
    for motion in args.motions:
        seq = simulate_sequence(SimConfig(scene=args.scene, motion=motion, frames=args.frames, width=W,
                                          height=H, seed=args.seed, sensor=sensor))
        if args.prior_bias or args.prior_noise or args.prior_shift:
            import dataclasses
            seq = dataclasses.replace(seq, prior_disp=corrupt_prior(seq.prior_disp, args.prior_bias, args.prior_noise,
                                                                    args.prior_shift, seed=args.seed))
        raw = list(seq.raw)
        if not args.no_nuc:   # as `tomgs enhance` does by default
            pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen)
            raw = [apply_fixed_pattern(r, pattern) for r in raw]
        images = np.stack(enhance_sequence(raw))
        local = tracking_images(raw)
        if args.gain_jitter:
            images = gain_jitter(images, args.seed)
            local = tracking_images(images)
        if args.perturb:
            seq0, before = seq, images
            seq, images = perturb(seq0, images, args.perturb)
            if args.perturb.startswith("drop"):
                _, local = perturb(seq0, local, args.perturb)
            else:   # the tracking image of what the camera saw instead (the occluder, the noise)
                changed = np.flatnonzero((images != before).reshape(len(images), -1).any(axis=1))
                local[changed] = tracking_images(images[changed])
        path = float(np.linalg.norm(np.diff(seq.T_wc[:, :3, 3], axis=0), axis=1).sum())
        kinds = ["local", "enhanced"] if args.tracking_image == "both" else [args.tracking_image]
        runs = []
        for kind in kinds:
            tag = "" if kind == "local" else " (enhanced)"
            timgs = local if kind == "local" else images
            runs.append(("tio flow" + tag, run_tracker(seq, timgs, prior=False, label=motion + " tio flow" + tag)))
            for v in ([] if args.no_prior else args.dso_variants):
                name = "tio flow + DSO prior" + ("" if v == "default" else f" ({v})") + tag
                runs.append((name, run_tracker(seq, timgs, prior=True, label=motion + " " + name,
                                               dso=DSO_VARIANTS[v]())))
            if not args.no_prior and args.paper_dso:
                runs.append(("tio flow + paper DSO" + tag,
                             run_tracker(seq, timgs, prior=True, label=motion + " tio flow + paper DSO" + tag,
                                         paper_dso=True)))
        if not args.no_colmap:
            runs.append(("colmap", run_colmap(seq, images)))
        for name, r in runs:
            rows.append((motion, name, path, r))
            print(f"{motion:10s} {name:22s} ATE {r['ate']:.4f} ({r['ate_pct']:.2f} % of {path:.2f}) "
                  f"posed {100 * r['posed']:.0f} %  {r['s_per_frame']:.3f} s/frame  kf {r.get('keyframes', 0)}"
                  + (f"  kf-depth err {100 * r['depth_err']:.1f} %" if "depth_err" in r else ""), flush=True)
    lines = [f"### Tracking ({args.scene}, {W}x{H}, {args.frames} frames, seed {args.seed}, "
             f"sensor NETD {sensor.netd_mk:.0f} mK, tracking image {args.tracking_image}"
             + (", gain jitter" if args.gain_jitter else "")
             + (f", prior bias {args.prior_bias} noise {args.prior_noise} shift {args.prior_shift}"
                if args.prior_bias or args.prior_noise or args.prior_shift else "") + ")", "",
             "| motion | method | ATE RMSE | % of path | posed | s/frame | kf depth err |",
             "|---|---|---|---|---|---|---|"]
    for motion, name, path, r in rows:
        de = f"{100 * r['depth_err']:.1f} %" if "depth_err" in r else "-"
        lines.append(f"| {motion} | {name} | {r['ate']:.4f} | {r['ate_pct']:.2f} % | {100 * r['posed']:.0f} % | "
                     f"{r['s_per_frame']:.3f} | {de} |")
    table = "\n".join(lines) + "\n"
    print(table)
    if args.write_results:
        p = Path(__file__).with_name("RESULTS.md")
        with open(p, "a") as f:
            f.write("\n" + table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
