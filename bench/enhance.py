"""Benchmark: ms/frame of every 16->8-bit conversion at 640x512 and 320x256, one thread.

    python bench/enhance.py [--frames 20] [--real tests/data/fieldscale_real]

Frames: the real Fieldscale samples when present (resized for 320x256), else a synthetic scene
with a hot object. OpenCV is limited to one thread; numpy here is single-threaded for these ops.
Target: Fieldscale <= 10 ms/frame at 640x512.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from tomgs_recon.enhance import EnhanceOptions, iter_enhance  # noqa: E402
from tomgs_recon.enhance.frozen import detect_frozen  # noqa: E402
from tomgs_recon.enhance.quality import sequence_figures  # noqa: E402

VARIANTS = [
    ("minmax", "minmax", {}),
    ("fieldscale", "fieldscale", {}),
    ("fieldscale --per-frame", "fieldscale", {"per_frame": True}),
    ("fieldscale --no-clahe", "fieldscale", {"clahe": False}),
    ("fieldscale-reference", "fieldscale", {"reference": True}),
    ("shin", "shin", {}),
    ("clahe", "clahe", {}),
    ("percentile", "percentile", {}),
    ("fixed", "fixed", {}),
]


def _frames(real: Path, n: int, size: tuple[int, int]) -> list[np.ndarray]:
    paths = sorted(real.glob("*.tiff")) if real.is_dir() else []
    if paths:
        from tomgs_formats.images import read_image
        base = [read_image(p) for p in paths]
    else:
        rng = np.random.default_rng(0)
        tex = cv2.GaussianBlur(rng.normal(0, 1, (512, 640)).astype(np.float32), (0, 0), 8)
        b = 3000 + 400 * tex / tex.std()
        b[200:230, 300:330] = 16383
        base = [np.clip(b + rng.normal(0, 5, b.shape), 0, 65535).astype(np.uint16) for _ in range(5)]
    order = list(range(len(base))) + list(range(len(base) - 2, 0, -1))  # ping-pong: no jumps
    out = []
    for i in range(n):
        f = base[order[i % len(order)]]
        if f.shape[::-1] != size:
            f = cv2.resize(f, size, interpolation=cv2.INTER_AREA)
        out.append(f)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--real", type=Path, default=Path(__file__).resolve().parent.parent / "tests" / "data" / "fieldscale_real")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    print(f"one thread (cv2.getNumThreads() = {cv2.getNumThreads()}); timings are noisy on a shared CPU")
    for size in ((640, 512), (320, 256)):
        frames = _frames(args.real, args.frames, size)
        print(f"\n{size[0]}x{size[1]}, {len(frames)} frames")
        print(f"  {'method':24s} {'ms/frame':>9s} {'x minmax':>9s} {'entropy':>8s} {'rms_ctr':>8s} "
              f"{'sat %':>6s} {'flicker':>8s}")
        base_ms = None
        for label, method, extra in VARIANTS:
            list(iter_enhance(frames[:2], method, EnhanceOptions(**extra)))  # warm-up
            t0 = time.perf_counter()
            out = list(iter_enhance(frames, method, EnhanceOptions(**extra)))
            ms = (time.perf_counter() - t0) * 1e3 / len(frames)
            base_ms = base_ms or ms
            f = sequence_figures(out)
            print(f"  {label:24s} {ms:9.2f} {ms / base_ms:9.1f} {f['entropy']:8.2f} "
                  f"{f['rms_local_contrast']:8.1f} {f['saturated_pct']:6.2f} {f['flicker']:8.3f}")
        t0 = time.perf_counter()
        detect_frozen(frames, np.arange(len(frames)) / 30.0)
        print(f"  {'detect_frozen':24s} {(time.perf_counter() - t0) * 1e3 / len(frames):9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
