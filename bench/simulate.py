"""Benchmark: ms/frame of `simulate_sequence` per scene at 640x512 and 320x256, with a breakdown
(ray casting, temperature texture, sensor + prior) and the extrapolated time for 240 frames.

    python bench/simulate.py [--frames 12] [--workers 0] [--scenes room,corridor,office]

Target: 240 frames at 640x512 in a few minutes on 2 cores. Timings on a machine
shared with other jobs are noisy; compare runs taken at the same time.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.simulate.layouts import build_scene
from tomgs_recon.simulate.scene import ray_cast, surface_temperature
from tomgs_recon.simulate.sequence import camera_rays, frame_times, make_camera
from tomgs_recon.simulate.trajectory import camera_path


def breakdown(scene_name: str, w: int, h: int, frames: int) -> dict:
    cfg = SimConfig(scene=scene_name, frames=frames, width=w, height=h)
    times = frame_times(cfg)
    scene = build_scene(scene_name, 0, path_length=4.0)
    T = camera_path(scene, "smooth", times, 0)
    rays = camera_rays(make_camera(w, h, cfg.hfov_deg))
    t_rc = t_tex = 0.0
    for i in range(frames):
        t0 = time.perf_counter()
        t, sid, local = ray_cast(scene, T[i], rays)
        t1 = time.perf_counter()
        world = T[i][:3, 3][None, :] + t[:, None] * (T[i][:3, :3] @ rays.dirs).T
        surface_temperature(scene, sid, local, world.astype(np.float32))
        t2 = time.perf_counter()
        t_rc += t1 - t0
        t_tex += t2 - t1
    return {"raycast_ms": 1000 * t_rc / frames, "texture_ms": 1000 * t_tex / frames,
            "objects": len(scene.boxes) + len(scene.cylinders)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--workers", type=int, default=0, help="render threads (0 = min(2, CPUs))")
    ap.add_argument("--scenes", default="room,corridor,office")
    args = ap.parse_args()
    print(f"{'scene':9s} {'size':8s} {'ms/frame':>9s} {'raycast':>8s} {'texture':>8s} {'objects':>7s} {'240 frames':>11s}")
    for scene in args.scenes.split(","):
        for w, h in ((640, 512), (320, 256)):
            t0 = time.perf_counter()
            simulate_sequence(SimConfig(scene=scene, frames=args.frames, width=w, height=h, workers=args.workers))
            ms = 1000 * (time.perf_counter() - t0) / args.frames
            b = breakdown(scene, w, h, min(args.frames, 4))
            print(f"{scene:9s} {w}x{h:<4d} {ms:9.0f} {b['raycast_ms']:8.0f} {b['texture_ms']:8.0f} "
                  f"{b['objects']:7d} {240 * ms / 1000:10.0f}s", flush=True)


if __name__ == "__main__":
    main()
