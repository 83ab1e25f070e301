"""Benchmark: temporal noise of the simulated sensor against the bundled real frames.

    python bench/sensor_noise.py [--real ../shared/data/fieldscale_real] [--netd-mk 50 116]

One estimator for both: per pixel, the difference of consecutive frames with its smooth part
(global drift, Gaussian sigma 8 px) removed; robust sigma 1.4826 * MAD / sqrt(2) per frame; and
the scene range (1-99 % percentiles of the raw counts). Fieldscale stretches each scene's range to
the 8-bit output, so **noise / range** is what reaches the mapper. The real sequence is nearly
still (median flow 0.02 px), so its frame differences are noise; the simulated frames are the same
temperature image through the sensor model, with fresh noise each time.

Baseline: the 116 mK sensor of samples/ (white 2.0 + row 0.6 counts).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from tomgs_formats.images import read_image
from tomgs_recon.simulate.sensor import SensorConfig, fixed_pattern, sensor_frame
from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "fieldscale_real"


def temporal_noise(frames: list[np.ndarray]) -> tuple[float, float]:
    """(median per-frame temporal sigma in counts, median 1-99 % scene range in counts)."""
    sig, rng = [], []
    for a, b in zip(frames[:-1], frames[1:]):
        d = a.astype(np.float64) - b.astype(np.float64)
        d -= cv2.GaussianBlur(d, (0, 0), 8)
        sig.append(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2))
        lo, hi = np.percentile(a, [1, 99])
        rng.append(hi - lo)
    return float(np.median(sig)), float(np.median(rng))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, default=DEFAULT_REAL)
    ap.add_argument("--netd-mk", type=float, nargs="+", default=[SensorConfig().netd_mk, 116.0])
    ap.add_argument("--size", default="320x256")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.lower().split("x"))
    rows = []
    files = sorted(p for p in a.real.iterdir() if p.suffix.lower() in (".tif", ".tiff", ".png"))
    if len(files) >= 2:
        real = [read_image(p) for p in files]
        rows.append((f"real {real[0].shape[1]}x{real[0].shape[0]} ({len(real)} frames)", None, *temporal_noise(real)))
        small = [cv2.resize(f.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) for f in real]
        rows.append((f"real resized to {w}x{h}", None, *temporal_noise(small)))
    else:
        print(f"no real frames under {a.real}: simulated rows only")
    temp = simulate_sequence(SimConfig(frames=2, width=w, height=h, keep_temperature=True)).temperature[0]
    for mk in a.netd_mk:
        cfg = SensorConfig().with_netd(mk)
        fp = fixed_pattern(h, w, cfg, np.random.default_rng(7))
        g = np.random.default_rng(1)
        sim = [sensor_frame(temp, fp, cfg, 0.5, g, cfg.psf_sigma_px * w / 320) for _ in range(5)]
        label = "simulated, default" if abs(mk - SensorConfig().netd_mk) < 0.05 else "simulated, baseline" if mk == 116.0 else "simulated"
        rows.append((f"{label} {w}x{h}", mk, *temporal_noise(sim)))
    print(f"\n{'source':40s} {'NETD mK':>8s} {'sigma':>8s} {'range':>8s} {'noise/range':>12s} {'x real':>7s}")
    ref = next((r for r in rows if r[0].startswith("real resized")), None)
    for name, mk, s, r in rows:
        rel = f"{(s / r) / (ref[2] / ref[3]):.2f}" if ref else "-"
        print(f"{name:40s} {('-' if mk is None else f'{mk:.0f}'):>8s} {s:8.2f} {r:8.0f} {s / r:12.4f} {rel:>7s}")


if __name__ == "__main__":
    main()
