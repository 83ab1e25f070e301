"""Rasterizer benchmark: forward / backward times of the torch and cpu backends at 320x256.

    python bench/raster.py [--sizes 5000 20000 50000] [--torch-max 20000] [--repeats 5]
    python bench/raster.py --sizes 50000 --torch-max 0 --baseline ../tomgs_old   # A/B, one process

Scenes: ``random_scene`` -- Gaussians uniformly inside the frustum at depth 2-6, opacity 0.2-0.95,
float32, identity pose, focal = width; "typical" has screen sigma 0.5-2 px (about 25 footprints
per pixel at 50k), "heavy" 0.8-4 px (about 75 per pixel at 50k). The loss is a weighted sum of gray, depth
and alpha so every gradient path runs. Times are medians after a warm-up call (the first cpu call
also reports the numba JIT / cache-load time). The torch backend is skipped above ``--torch-max``
Gaussians; for larger scenes its time is extrapolated linearly per Gaussian from the largest size
measured (marked "~"), and the ratio uses that estimate.

``--baseline DIR`` imports the rasterizer of another checkout (``DIR/tomgs_recon/mapping``) under
the package name ``raster_baseline`` and times its cpu backend in the same process, alternating
calls with the current one (a shared machine's load hits both alike); it also prints the largest
difference of the images and gradients between the two.
"""
from __future__ import annotations

import os

# torch's libgomp workers spin after every parallel op and starve numba's threads on 2 cores
# (observed 5-10x slower cpu backend); must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import importlib
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path

import torch

from tomgs_recon.mapping.raster import rasterize, random_scene

SCENES = {"typical": (0.5, 2.0), "heavy": (0.8, 4.0)}


def load_baseline(root: str):
    """``rasterize`` of the checkout at ``root``, imported as package ``raster_baseline``.

    Its numba kernels cache into a separate folder: a cache entry written under the foreign package
    name would otherwise be loaded by that checkout's own runs and fail to unpickle.
    """
    import numba

    import tomgs_recon.mapping.raster_cpu  # noqa: F401  (this tree's kernels keep their cache)
    mapping = Path(root).resolve() / "tomgs_recon" / "mapping"
    cache = Path(tempfile.gettempdir()) / f"tomgs-numba-baseline-{os.getuid()}"
    saved = os.environ.get("NUMBA_CACHE_DIR"), numba.config.CACHE_DIR
    os.environ["NUMBA_CACHE_DIR"] = numba.config.CACHE_DIR = str(cache)
    try:
        pkg = types.ModuleType("raster_baseline")
        pkg.__path__ = [str(mapping)]
        sys.modules["raster_baseline"] = pkg
        for name in ("raster", "raster_cpu_kernels", "raster_cpu_project", "raster_cpu"):
            importlib.import_module(f"raster_baseline.{name}")
    finally:
        if saved[0] is None:
            os.environ.pop("NUMBA_CACHE_DIR", None)
        else:
            os.environ["NUMBA_CACHE_DIR"] = saved[0]
        numba.config.CACHE_DIR = saved[1]
    return sys.modules["raster_baseline.raster"].rasterize


def _one_call(raster_fn, backend, scene, width, height, w):
    """(fwd s, bwd s, CPU s, [gray, depth, alpha, input grads..., absgrad]) of one render."""
    c0 = time.process_time()
    ins = [x.clone().requires_grad_(True) for x in scene[:5]]
    t0 = time.perf_counter()
    out = raster_fn(*ins, scene[5], scene[6], width, height, backend=backend, bg=0.1)
    t1 = time.perf_counter()
    ((out.gray * w[0]).sum() + (out.depth * w[1]).sum() + (out.alpha * w[2]).sum()).backward()
    ag = out.absgrad()
    t2 = time.perf_counter()
    vals = [out.gray.detach(), out.depth.detach(), out.alpha.detach()] + [x.grad for x in ins] + [ag]
    return t1 - t0, t2 - t1, time.process_time() - c0, vals


def _summary(rows):
    fwd, bwd, cpu = ([r[i] for r in rows[1:]] for i in range(3))
    tot = [f + b for f, b in zip(fwd, bwd)]
    return statistics.median(fwd), statistics.median(bwd), min(tot), statistics.median(cpu)


def _time_backend(backend, scene, width, height, repeats, baseline=None):
    """Medians (fwd, bwd, best fwd+bwd, CPU s) after a warm-up call; with ``baseline`` (another
    ``rasterize``) also its medians and the largest output difference, calls alternating."""
    g = torch.Generator().manual_seed(0)
    w = [torch.randn(height, width, generator=g) for _ in range(3)]
    rows, base_rows = [], []
    diff = 0.0
    for _ in range(repeats + 1):
        rows.append(_one_call(rasterize, backend, scene, width, height, w))
        if baseline is not None:
            base_rows.append(_one_call(baseline, backend, scene, width, height, w))
            diff = max([diff] + [((a - b).abs().max() / a.abs().max().clamp_min(1e-30)).item()
                                 for a, b in zip(base_rows[-1][3], rows[-1][3])])
    if baseline is None:
        return _summary(rows)
    return _summary(rows), _summary(base_rows), diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 50000])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--torch-max", type=int, default=5000, help="largest N run on the torch backend")
    ap.add_argument("--scenes", nargs="+", default=["typical", "heavy"], choices=list(SCENES))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch/numba threads (default: as set)")
    ap.add_argument("--baseline", default=None, help="checkout whose cpu rasterizer is timed alongside")
    args = ap.parse_args(argv)
    if args.baseline:
        return _ab(args)
    if args.threads:
        torch.set_num_threads(args.threads)
        import numba
        numba.set_num_threads(args.threads)
    import numba

    import tomgs_recon.mapping.raster_cpu  # noqa: F401  (import cost is not JIT)
    t0 = time.perf_counter()
    tiny = random_scene(50, 32, 32, seed=0)
    ins = [x.clone().requires_grad_(True) for x in tiny[:5]]
    rasterize(*ins, tiny[5], tiny[6], 32, 32, backend="cpu").gray.sum().backward()
    jit = time.perf_counter() - t0
    print(f"threads: torch {torch.get_num_threads()}, numba {numba.get_num_threads()} "
          f"({numba.threading_layer()}), OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}; "
          f"cpu first call (numba JIT or cache load): {jit:.2f} s")
    for scene_name in args.scenes:
        print(f"scene {scene_name}: screen sigma {SCENES[scene_name][0]}-{SCENES[scene_name][1]} px, "
              f"{args.width}x{args.height}")
        print(f"{'N':>7} {'torch fwd':>10} {'torch bwd':>10} {'cpu fwd':>9} {'cpu bwd':>9} {'cpu total':>10} {'cpu best':>9} {'cpu-time':>9} {'ratio':>7}")
        per_g = None
        for n in args.sizes:
            scene = random_scene(n, args.width, args.height, seed=1, px_sigma=SCENES[scene_name])
            cf, cb, cbest, ccpu = _time_backend("cpu", scene, args.width, args.height, args.repeats)
            if n <= args.torch_max:
                tf, tb, _, _ = _time_backend("torch", scene, args.width, args.height, max(1, args.repeats // 2))
                per_g = (tf / n, tb / n)
                mark = " "
            elif per_g is not None:
                tf, tb = per_g[0] * n, per_g[1] * n
                mark = "~"
            else:
                tf = tb = float("nan")
                mark = "?"
            ratio = (tf + tb) / (cf + cb)
            print(f"{n:>7} {mark}{tf:>9.3f} {mark}{tb:>9.3f} {cf:>9.4f} {cb:>9.4f} {cf + cb:>10.4f} {cbest:>9.4f} {ccpu:>9.4f} "
                  f"{mark}{ratio:>6.1f}x")
    print("times in seconds (median after warm-up; 'cpu best' = fastest fwd+bwd; 'cpu-time' = process CPU "
          "seconds of fwd+bwd summed over threads); '~' = torch extrapolated linearly per Gaussian "
          "from the largest N it ran; the CPU is shared, so figures are noisy")
    return 0


def _ab(args) -> int:
    """Current vs ``--baseline`` cpu backend, alternating calls in this process."""
    base = load_baseline(args.baseline)
    tiny = random_scene(50, 32, 32, seed=0)
    for fn in (rasterize, base):                       # JIT / cache load outside the timings
        ins = [x.clone().requires_grad_(True) for x in tiny[:5]]
        fn(*ins, tiny[5], tiny[6], 32, 32, backend="cpu").gray.sum().backward()
    print(f"A/B: current tree vs baseline {args.baseline}, {args.width}x{args.height}, "
          f"{args.repeats} repeats after a warm-up, calls alternating")
    print(f"{'scene':>8} {'N':>7} {'':>9} {'fwd':>8} {'bwd':>8} {'total':>8} {'best':>8} {'CPU s':>8}")
    for scene_name in args.scenes:
        for n in args.sizes:
            scene = random_scene(n, args.width, args.height, seed=1, px_sigma=SCENES[scene_name])
            new, old, diff = _time_backend("cpu", scene, args.width, args.height, args.repeats, base)
            for label, (f, b, best, c) in (("baseline", old), ("current", new)):
                print(f"{scene_name:>8} {n:>7} {label:>9} {f:>8.4f} {b:>8.4f} {f + b:>8.4f} {best:>8.4f} {c:>8.4f}")
            print(f"{'':>8} {'':>7} {'ratio':>9} {old[0] / new[0]:>7.2f}x {old[1] / new[1]:>7.2f}x "
                  f"{(old[0] + old[1]) / (new[0] + new[1]):>7.2f}x {'':>8} {old[3] / new[3]:>7.2f}x   "
                  f"max relative output difference {diff:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
