"""Benchmark: mapping a simulated sequence with fixed poses; held-out PSNR/SSIM, time, throughput.

    python bench/map.py [--frames 240] [--size 320x256] [--backend cpu] [--kf-every 4]
                        [--support-gap 4] [--netd-mk 50] [--invalid 0.3] [--iterations N]
                        [--final-iterations N] [--profile] [--out DIR]

Data: ``simulate_sequence`` (room scene, smooth motion) at the given size; raw frames enhanced with
Fieldscale (sequence mode). "Tracked" inputs are emulated from ground truth: poses = GT, keyframes =
every ``--kf-every``-th frame that is not a held-out candidate (multiples of 5), tracked depth = GT
depth with a fraction ``--invalid`` of pixels marked high-error (random blobs), which the proxy depth
(eq. 12–13) fills from the simulated disparity prior. Held-out protocol (MonoGS): every 5th frame not
used as a mapping keyframe, rendered and compared with its enhanced frame (PSNR/SSIM in [0, 1]).

Targets: held-out PSNR >= 30 dB; mapping <= 10 min on 2 cores with the cpu backend.
Timings on a shared machine are noisy.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import torch

from tomgs_formats.appearance import AppearanceGrids, write_appearance
from tomgs_formats.images import write_png
from tomgs_formats.mapdocs import write_train_log
from tomgs_formats.splat_ply import write_splat_ply
from tomgs_recon.evaluation.image_metrics import psnr, ssim
from tomgs_recon.evaluation.plots import contact_sheet, loss_curve
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.mapping.appearance import appearance_at, remove_sensor_field, terms_in_time
from tomgs_recon.mapping.keyframes import support_frames
from tomgs_recon.mapping.mapper import MapConfig, train_map
from tomgs_recon.mapping.proxy_depth import proxy_depth
from tomgs_recon.mapping.radiometry import fill_uncovered, fit_gain_offset, fit_normalisation
from tomgs_recon.enhance.pipeline import enhance_replaced
from tomgs_recon.stages.map import radiometric_mapper_config
from tomgs_recon.mapping.raster import rasterize
from tomgs_recon.mapping.schedule import refinement_plan
from tomgs_recon.simulate.sensor import SensorConfig
from tomgs_recon.stages.map import MapStageConfig
from tomgs_recon.stages.render import RenderConfig
from tomgs_recon.stages.common import is_heldout
from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence

from map_profile import profiled, set_field


def _psnr_fit(alone: np.ndarray, target: np.ndarray) -> float:
    """PSNR of the map alone against ``target`` after a per-frame gain/offset fit (as `tomgs eval`)."""
    gain, off = fit_gain_offset(alone, target)
    return psnr(np.clip(gain * alone + off, 0, 1), np.clip(target, 0, 1))


def heldout_mask(n: int) -> np.ndarray:
    """Frames of the held-out protocol (the stages' :func:`is_heldout`) as a boolean mask."""
    return np.array([is_heldout(i) for i in range(n)], bool)


def _blobs(shape, frac, rng):
    """Random smooth blobs covering about ``frac`` of the image (the 'high-error' pixels)."""
    if frac <= 0:
        return np.zeros(shape, bool)
    noise = cv2.GaussianBlur(rng.normal(size=shape).astype(np.float32), (0, 0), max(shape) / 30)
    return noise > np.quantile(noise, 1 - frac)


def consistency_ceiling(enh, depth, T_wc, cam, frames, offsets=(1, 3, 6)) -> float:
    """PSNR of enhanced frame i against frame i+d warped into it with ground-truth depth and
    poses (non-occluded pixels). Tone-mapping changes and sensor noise between two frames cap what
    any static map can reproduce: a perfect map removes one frame's noise, so its held-out PSNR
    can exceed this pairwise figure by at most ~3 dB."""
    h, w = enh.shape[1:]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    out = []
    for i in frames:
        for d in offsets:
            j = i + d
            if j >= len(enh):
                continue
            z = depth[i].astype(np.float64)
            X = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], -1).reshape(-1, 3)
            T = invert_pose(T_wc[j]) @ T_wc[i]
            Y = X @ T[:3, :3].T + T[:3, 3]
            mx = (Y[:, 0] / Y[:, 2] * cam.fx + cam.cx).reshape(h, w).astype(np.float32)
            my = (Y[:, 1] / Y[:, 2] * cam.fy + cam.cy).reshape(h, w).astype(np.float32)
            wi = cv2.remap(enh[j], mx, my, cv2.INTER_LINEAR)
            wd = cv2.remap(depth[j].astype(np.float32), mx, my, cv2.INTER_NEAREST)
            ok = (mx > 1) & (mx < w - 2) & (my > 1) & (my < h - 2) & (np.abs(wd - Y[:, 2].reshape(h, w)) < 0.03 * wd)
            if ok.sum() > 100:
                out.append(psnr(wi[ok], enh[i][ok]))
    return float(np.mean(out)) if out else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--scene", default="room")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--kf-every", type=int, default=4)
    ap.add_argument("--invalid", type=float, default=0.3, help="fraction of high-error tracked-depth pixels")
    ap.add_argument("--iterations", type=int, default=None, help="iterations per keyframe")
    ap.add_argument("--init-iterations", type=int, default=None)
    ap.add_argument("--final-iterations", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads outside mapping (numba uses its own)")
    ap.add_argument("--images", default="fieldscale", choices=["fieldscale", "clean"],
                    help="fieldscale: enhanced raw frames; clean: noise-free temperature, one global stretch "
                         "(separates mapper quality from sensor noise / fixed pattern that no static map can fit)")
    ap.add_argument("--support-gap", type=int, default=MapStageConfig().support_gap,
                    help="add support views (photometric only) so that mapping views are at most this many "
                         "frames apart (`tomgs map --support-gap`; never on held-out candidates here)")
    ap.add_argument("--netd-mk", type=float, default=None,
                    help="sensor temporal noise (NETD, mK) [default: SensorConfig's, 50 mK; 116 = the earlier bench sensor]")
    ap.add_argument("--no-nuc", action="store_true", help="skip the scene-based NUC that `tomgs enhance` applies")
    ap.add_argument("--target", default="radiometric", choices=["radiometric", "enhanced"],
                    help="radiometric: the map fits the NUC-corrected counts (one sequence-wide normalisation, "
                         "as `tomgs map` for 14/16-bit input); enhanced: the 8-bit Fieldscale frames")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a MapConfig field (e.g. --set spawn_downsample=8, --set loss.lambda_ssim=0.1)")
    ap.add_argument("--profile", action="store_true",
                    help="time each part of the mapping run (bench/map_profile.py) and print the table")
    ap.add_argument("--out", type=Path, default=None, help="write results.json, train_log.json, splats.ply, appearance.npz, loss_curve.png, heldout_sheet.png and (radiometric) heldout_views.npz (held-out renders, raw frames, for analyses without re-mapping) here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    w, h = (int(v) for v in a.size.lower().split("x"))

    t0 = time.perf_counter()
    sensor = SensorConfig() if a.netd_mk is None else SensorConfig().with_netd(a.netd_mk)
    seq = simulate_sequence(SimConfig(scene=a.scene, frames=a.frames, width=w, height=h, seed=0,
                                      keep_temperature=True, sensor=sensor))
    if a.images == "clean":
        tmp = seq.temperature.astype(np.float64)
        lo, hi = np.percentile(tmp, 0.5), np.percentile(tmp, 99.5)
        enh = np.clip((tmp - lo) / (hi - lo), 0, 1).astype(np.float32)
        enh_quiet, noise_psnr = enh, float("inf")
    else:
        from tomgs_recon.enhance import enhance_sequence
        from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
        raw = list(seq.raw)
        if not a.no_nuc:   # as `tomgs enhance` does by default
            pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen & ~heldout_mask(a.frames))
            raw = [apply_fixed_pattern(r, pattern) for r in raw]
        enh = np.stack(enhance_sequence(raw, "fieldscale")).astype(np.float32) / 255.0
        # the same sequence from a sensor without temporal noise (same scene, pattern, drift):
        # how close the map is to the scene, separately from the noise no map can predict
        quiet = simulate_sequence(SimConfig(scene=a.scene, frames=a.frames, width=w, height=h, seed=0,
                                            sensor=SensorConfig(temporal_sigma=0.0, row_noise_sigma=0.0)))
        raw_q = list(quiet.raw)
        if not a.no_nuc:
            pattern_q, _ = estimate_fixed_pattern(raw_q, NUCConfig(), usable=~quiet.frozen & ~heldout_mask(a.frames))
            raw_q = [apply_fixed_pattern(r, pattern_q) for r in raw_q]
        enh_quiet = np.stack(enhance_sequence(raw_q, "fieldscale")).astype(np.float32) / 255.0
        noise_psnr = float(np.mean([psnr(enh_quiet[i], enh[i]) for i in range(a.frames) if is_heldout(i)]))
    t_sim = time.perf_counter() - t0
    T_cw = invert_pose(seq.T_wc)
    n = a.frames
    kfs = [i for i in range(0, n, a.kf_every) if not is_heldout(i)]
    if 1 not in kfs and 0 not in kfs:
        kfs = [1] + kfs
    sup = set(support_frames(kfs, n, a.support_gap, exclude=np.flatnonzero(heldout_mask(n))))
    kfs = sorted(set(kfs) | sup)
    is_sup = np.array([k in sup for k in kfs])
    rng = np.random.default_rng(0)
    prox, val, res, errs = [], [], [], []
    for k in kfs:
        if k in sup:   # no depth for support views
            prox.append(np.zeros((h, w), np.float32)), val.append(np.zeros((h, w), bool))
            continue
        bad = _blobs((h, w), a.invalid, rng)
        r = proxy_depth(np.where(bad, 0, seq.depth[k]), ~bad, seq.prior_disp[k], "disparity")
        prox.append(r.depth), val.append(r.valid), res.append(r.residual)
        fill = bad & (r.depth > 0)
        if fill.any():   # relative error of the prior-filled pixels (eq. 13) vs ground truth
            errs.append(np.median(np.abs(r.depth[fill] - seq.depth[k][fill]) / seq.depth[k][fill]))
    filled_err = float(np.median(errs)) if errs else float("nan")
    cfg = MapConfig(backend=a.backend)
    radiometric = a.target == "radiometric" and a.images != "clean"
    rad = None
    if radiometric:   # as `tomgs map` on 14/16-bit input
        rad = fit_normalisation([raw[k] for k in kfs])
        images = np.stack([rad.normalise(r) for r in raw])
        cfg = radiometric_mapper_config(cfg)
    else:
        images = enh
    if a.iterations is not None:
        cfg.iters_per_keyframe = a.iterations
    if a.init_iterations is not None:
        cfg.init_iterations = a.init_iterations
    if a.final_iterations is not None:
        cfg.final_iterations = a.final_iterations
    for kv in a.set:
        set_field(cfg, kv)
    t1, c1 = time.perf_counter(), time.process_time()
    n_final = sum(refinement_plan(cfg, len(kfs), cfg.coarse_factor > 1))

    def _report(st: dict) -> None:   # plain progress lines (rich bars do not show in a log file)
        print(f"  [{time.perf_counter() - t1:7.1f} s] phase {st['phase']}, keyframe {st['next_cand']}/{len(kfs)}, "
              f"refinement {st['final_iter']}/{n_final}, {st['model']['means'].shape[0]} Gaussians",
              flush=True)

    with profiled() if a.profile else contextlib.nullcontext() as prof:
        model, log = train_map(images[kfs], T_cw[kfs], np.stack(prox), np.stack(val), seq.camera, cfg,
                               progress=False, checkpoint_cb=_report, support=is_sup)
    t_map, cpu_map = time.perf_counter() - t1, time.process_time() - c1
    if prof is not None:
        prof.print(f"bench/map.py --frames {a.frames} --size {a.size} --scene {a.scene} {' '.join(a.set)}")

    used = {kfs[i] for i in log["keyframes_used"]}
    held = [i for i in range(n) if is_heldout(i) and i not in used]
    app = log.pop("appearance")
    field, drift = log.pop("sensor_field"), log.pop("sensor_drift")
    app_frames = [kfs[i] for i in log["keyframes_used"]]
    ps, ss, tr, pq, pc = [], [], [], [], []
    m = model
    term_fit = RenderConfig().term_fit   # as `tomgs render` (no frozen frames here: one drift segment)

    def render_view(i: int) -> tuple[np.ndarray, np.ndarray]:
        """(with the sensor field and the appearance interpolated from the keyframes around frame i,
        canonical: the map alone, as the PLY holds it)."""
        with torch.no_grad():
            out = rasterize(m.means, m.quats, m.scales, m.opacities, m.gray, T_cw[i], seq.camera.K, w, h,
                            backend=a.backend)
            canon = out.gray.clamp(0, 1).numpy()
            used_kf = log["keyframes_used"]
            v = torch.as_tensor(fill_uncovered(out.gray.numpy(), out.alpha.numpy())) if radiometric else out.gray
            g = appearance_at(v, i, app_frames, None if app is None else app[used_kf], field,
                              None if field is None else drift[used_kf], term_fit if radiometric else 0)
            return (g.numpy() if radiometric else g.clamp(0, 1).numpy()), canon

    rendered = {i: render_view(i) for i in held}
    protocol_ceiling = None
    if radiometric:   # the paper's protocol: the enhancement applied to the rendered counts
        counts = {i: rad.to_counts(rendered[i][0]) for i in held}
        enh_r = enhance_replaced(raw, {i: np.clip(np.rint(c), 0, 65535).astype(np.uint16) for i, c in counts.items()})
        eight = {i: enh_r[i].astype(np.float32) / 255.0 for i in held}
        # what a perfect render would score in this protocol: the noise-free sensor's frame in place
        quiet_in = enhance_replaced(raw, {i: raw_q[i] for i in held})
        protocol_ceiling = float(np.mean([psnr(quiet_in[i].astype(np.float32) / 255.0, enh[i]) for i in held]))
    else:
        eight = {i: rendered[i][0] for i in held}
    p_ply, p_noff, p_flat, mae_c, t_raw, t_gt, t_gt_rmse = [], [], [], [], [], [], []
    # linear calibration from reference temperatures in the mapping views only (as a calibration
    # from known surfaces would be): least squares of ground-truth kelvin on NUC-corrected counts
    sub = np.s_[::4, ::4]
    k_per_count, k_off = fit_gain_offset(np.stack([raw[k][sub] for k in kfs]).astype(np.float64),
                                         np.stack([seq.temperature[k][sub] for k in kfs]).astype(np.float64)
                                         + 273.15) if radiometric else (None, None)
    for i in held:
        g, canon = eight[i], rendered[i][1]
        ps.append(psnr(g, enh[i]))
        pq.append(psnr(g, enh_quiet[i]))
        ss.append(ssim(g, enh[i]))
        pc.append(psnr(canon, enh[i]))
        target = rad.normalise(raw[i]) if radiometric else enh[i]
        p_ply.append(_psnr_fit(canon, target))
        if field is not None:   # as `tomgs eval`: the sequence-wide flat field, then the frame's drift shape too
            p_noff.append(p_ply[-1])
            p_ply[-1] = _psnr_fit(canon, remove_sensor_field(target, field))
            amp = float(terms_in_time(drift[log["keyframes_used"]], app_frames, i, term_fit))
            p_flat.append(_psnr_fit(canon, remove_sensor_field(target, field, amp)))
        if radiometric:
            c = counts[i]
            mae_c.append(float(np.abs(c - raw[i].astype(np.float64)).mean()))
            t_raw.append(mae_c[-1] * k_per_count)
            err = k_per_count * c + k_off - (seq.temperature[i].astype(np.float64) + 273.15)
            t_gt.append(float(np.abs(err).mean()))
            t_gt_rmse.append(float(np.sqrt((err ** 2).mean())))
    for k in sorted(used)[:10]:
        g = render_view(k)[0]
        tr.append(psnr(np.clip(g, 0, 1), images[k]))
    # rasterizer throughput on the final map (forward + backward, one view)
    p = {k: getattr(m, k).detach().clone().requires_grad_(True) for k in ("means", "quats", "log_scales", "opacity_logits", "gray")}
    ts = []
    for _ in range(3):
        tt = time.perf_counter()
        out = rasterize(p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["opacity_logits"]), p["gray"],
                        T_cw[kfs[0]], seq.camera.K, w, h, backend=a.backend)
        (out.gray.mean() + out.depth.mean()).backward()
        ts.append(time.perf_counter() - tt)
    fb = float(np.median(ts))
    ceiling = consistency_ceiling(enh, seq.depth, seq.T_wc, seq.camera, held)
    results = {
        "frames": n, "size": f"{w}x{h}", "images": a.images, "netd_mk": sensor.netd_mk, "backend": log["backend"], "tracker_keyframes": len(kfs) - len(sup), "support_views": len(sup),
        "keyframes_used": len(used), "heldout_views": len(held),
        "psnr_heldout": float(np.mean(ps)), "ssim_heldout": float(np.mean(ss)), "psnr_train": float(np.mean(tr)),
        "psnr_heldout_min": float(np.min(ps)), "pairwise_consistency_psnr": ceiling,
        "psnr_heldout_vs_noise_free": float(np.mean(pq)), "psnr_heldout_canonical": float(np.mean(pc)),
        "appearance": app is not None, "target": a.target if radiometric else "enhanced",
        "psnr_ply": float(np.mean(p_ply)), "psnr_ply_min": float(np.min(p_ply)),
        "psnr_ply_no_flat_field": float(np.mean(p_noff)) if p_noff else None,
        "psnr_ply_no_flat_field_min": float(np.min(p_noff)) if p_noff else None,
        "psnr_protocol_ceiling": protocol_ceiling,
        "psnr_ply_flat_field": float(np.mean(p_flat)) if p_flat else None,
        "psnr_ply_flat_field_min": float(np.min(p_flat)) if p_flat else None,
        "radiometric_mae_counts": float(np.mean(mae_c)) if mae_c else None,
        "temperature_mae_k_vs_raw": float(np.mean(t_raw)) if t_raw else None,
        "temperature_mae_k_vs_gt": float(np.mean(t_gt)) if t_gt else None,
        "temperature_rmse_k_vs_gt": float(np.mean(t_gt_rmse)) if t_gt else None,
        "radiometry": rad.to_dict() if rad else None, "kelvin_per_count": k_per_count, "kelvin_offset": k_off,
        "psnr_heldout_per_frame": {int(i): round(float(v), 2) for i, v in zip(held, ps)},
        "psnr_ply_per_frame": {int(i): round(float(v), 2) for i, v in zip(held, p_ply)},
        "psnr_ply_no_flat_field_per_frame": {int(i): round(float(v), 2) for i, v in zip(held, p_noff)},
        "mae_counts_per_frame": {int(i): round(float(v), 2) for i, v in zip(held, mae_c)}, "noise_only_psnr": noise_psnr, "nuc": not a.no_nuc, "gaussians": len(model), "map_seconds": t_map, "map_cpu_seconds": cpu_map,
        "sim_enhance_seconds": t_sim, "iterations": len(log["iter"]), "renders": log["renders"],
        "render_ms_mean_training": log["render_ms"], "fwd_bwd_ms_final_map": 1000 * fb,
        "proxy_prior_fit_residual_median": float(np.nanmedian(res)), "proxy_rel_depth_err_median": filled_err,
        "messages": log["messages"], "config": asdict(cfg),
    }
    print(f"\nmap bench ({n} frames {w}x{h}, sensor NETD {sensor.netd_mk:.0f} mK, images {a.images}, backend {log['backend']}; shared CPU, timings noisy)")
    print(f"  keyframes: {len(kfs) - len(sup)} from the 'tracker' + {len(sup)} support views, {len(used)} kept "
          f"({len(log['support_used'])} support); held-out views {len(held)}")
    print(f"  held-out PSNR {results['psnr_heldout']:.2f} dB (min {results['psnr_heldout_min']:.2f}), "
          f"SSIM {results['ssim_heldout']:.4f}; train-view PSNR {results['psnr_train']:.2f} dB   [target >= 30 dB]")
    if app is not None:
        print(f"  (with keyframe appearance interpolated in time; canonical map without it: "
              f"{results['psnr_heldout_canonical']:.2f} dB)")
    print(f"  psnr_ply (the map alone vs the held-out frame in the sequence-wide tone map, global gain/offset fit): "
          f"{results['psnr_ply']:.2f} dB (min {results['psnr_ply_min']:.2f})   [target >= 30 dB]")
    if p_flat:
        print(f"  (psnr_ply removes the sequence-wide flat field, the static part of the map's camera-fixed field; "
              f"without it {results['psnr_ply_no_flat_field']:.2f} dB (min {results['psnr_ply_no_flat_field_min']:.2f}); "
              f"also removing the frame's drift shape {results['psnr_ply_flat_field']:.2f} dB "
              f"(min {results['psnr_ply_flat_field_min']:.2f}))")
    if radiometric:
        print(f"  protocol ceiling (the noise-free sensor's frame enhanced in place of each held-out frame): "
              f"{protocol_ceiling:.2f} dB")
        print(f"  radiometric MAE {results['radiometric_mae_counts']:.2f} counts; temperature MAE vs the raw frame "
              f"{results['temperature_mae_k_vs_raw']:.3f} K, vs ground truth {results['temperature_mae_k_vs_gt']:.3f} K "
              f"(RMSE {results['temperature_rmse_k_vs_gt']:.3f} K; linear calibration {k_per_count:.4f} K/count "
              f"+ {k_off:.2f} K fitted on the mapping views)")
    print(f"  Gaussians {len(model)}; mapping {t_map:.1f} s [target <= 600 s] ({cpu_map:.1f} CPU s, both cores; "
          f"{t_map / max(len(used) - len(log['support_used']), 1):.2f} s per keyframe), {len(log['iter'])} iterations, "
          f"{log['renders']} renders")
    print(f"  rasterizer: {log['render_ms']:.1f} ms per training render (fwd+bwd share), "
          f"{1000 * fb:.1f} ms fwd+bwd on the final map ({len(model) / fb / 1e6:.2f} M Gaussians/s)")
    print(f"  proxy depth: prior fit residual {results['proxy_prior_fit_residual_median']:.3f} (median, relative), "
          f"filled-pixel depth error {results['proxy_rel_depth_err_median']:.3f} (median, relative)")
    print(f"  held-out PSNR against the noise-free sensor's enhanced frames {results['psnr_heldout_vs_noise_free']:.2f} dB; "
          f"the temporal noise alone: {noise_psnr:.2f} dB (noisy vs noise-free enhanced frame)")
    print(f"  frame-to-frame consistency of the images (GT warp): {ceiling:.2f} dB pairwise "
          f"(a perfect static map can gain at most ~3 dB over this)")
    for msg in log["messages"]:
        print("  note:", msg)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
        write_train_log(a.out / "train_log.json", log)
        write_splat_ply(a.out / "splats.ply", **model.to_ply_arrays())
        if app is not None:
            write_appearance(a.out / "appearance.npz", AppearanceGrids(app[log["keyframes_used"]], np.asarray(app_frames),
                                                                   log["appearance_cell_px"], w, h, field,
                                                                   None if drift is None else drift[log["keyframes_used"]]))
        # the two worst held-out views and the best: render | enhanced frame | |error| x4
        order = np.argsort(ps)
        picked = list(order[:2]) + list(order[-1:])
        u8 = lambda x: (np.clip(x, 0, 1) * 255).astype(np.uint8)  # noqa: E731
        rows = []
        for j in picked:
            i = held[j]
            g = eight[i]
            rows.append([u8(g), u8(enh[i]), u8(4 * np.abs(g - enh[i]))])
        write_png(a.out / "heldout_sheet.png", contact_sheet(rows, ["render", "enhanced", "|error| x4"]))
        print("  heldout_sheet.png rows: " + ", ".join(f"frame {held[j]} {ps[j]:.2f} dB" for j in picked))
        if radiometric:   # what the held-out views were scored with, for analyses without re-mapping
            np.savez_compressed(a.out / "heldout_views.npz", held=np.asarray(held), kfs=np.asarray(kfs),
                                app_frames=np.asarray(app_frames), canonical=np.stack([rendered[i][1] for i in held]),
                                counts=np.stack([counts[i] for i in held]).astype(np.float32),
                                eight=np.stack([eight[i] for i in held]).astype(np.float32),
                                raw=np.stack(raw).astype(np.uint16), frozen=seq.frozen, timestamps=seq.timestamps,
                                lo_hi=np.array([rad.lo, rad.hi]))
        it = np.asarray(log["iter"])
        write_png(a.out / "loss_curve.png", loss_curve(it, {k: log[k] for k in ("loss", "l1", "depth_l1")},
                                                       "bench/map.py mapping loss"))


if __name__ == "__main__":
    main()
