"""``simulate_sequence(SimConfig) -> SimSequence``: the in-memory synthetic thermal sequence.

Pure arrays, no file I/O (the stage ``tomgs_recon.stages.simulate`` writes them). Deterministic
per seed: every random draw comes from a ``SeedSequence`` keyed by (seed, purpose[, frame]).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.simulate.layouts import build_scene
from tomgs_recon.simulate.scene import (
    SCENES, Box, Material, RayBundle, Scene, make_ray_bundle, ray_cast, surface_temperature,
)
from tomgs_recon.simulate.sensor import (
    FixedPattern, PriorConfig, SensorConfig, ffc_schedule, fixed_pattern, lowfreq_field, prior_affine,
    sensor_frame, simulate_prior,
)
from tomgs_recon.simulate.trajectory import MOTIONS, camera_path, corridor_path_length

# radtan coefficients used with ``distortion=True`` (moderate barrel distortion of a wide
# thermal lens; same order of magnitude as the RRXIO Boson calibration, docs/thermal.md §4.3)
DEFAULT_DISTORTION = (-0.12, 0.05, 0.0008, -0.0005)


@dataclass
class SimConfig:
    """What to simulate. Defaults: a 640x512 30 Hz room walk (Boson/A65-class sensor size)."""

    scene: str = "room"
    """one of scene.SCENES"""
    motion: str = "smooth"
    """one of trajectory.MOTIONS (smooth | aggressive | pan | drive | revisit | loop)"""
    frames: int = 240
    """number of frames"""
    width: int = 640
    """image width (px)"""
    height: int = 512
    """image height (px)"""
    fps: float = 30.0
    """frame rate (Hz)"""
    seed: int = 0
    """random seed (output bit-identical per seed)"""
    ffc: bool = False
    """bursts of frozen frames (flat-field correction)"""
    distortion: bool = False
    """render through radtan distortion (DEFAULT_DISTORTION)"""
    hfov_deg: float = 76.0
    """horizontal field of view (Boson 640 with 4.9 mm lens ~ 75 deg)"""
    t0: float = 0.0
    """timestamp of the first frame, seconds"""
    time_jitter: float = 0.0002
    """s, uniform jitter of the frame times (strictly increasing)"""
    keep_temperature: bool = False
    """also return the noise-free temperature images"""
    moving_object: bool = False
    """a warm box crossing the view on its own path (passing car)"""
    blank: tuple[int, int] = (0, 0)
    """(first frame, count): lens covered, a uniform 22 degC scene seen through the sensor (noise and fixed
    pattern remain)"""
    workers: int = 0
    """render threads (0 = min(2, CPUs)); output does not depend on it"""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """the simulated sensor (noise, fixed pattern, drift, FFC)"""
    prior: PriorConfig = field(default_factory=PriorConfig)
    """the simulated monocular depth prior"""

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise InputError(f"unknown scene {self.scene!r} (choose from {', '.join(SCENES)})")
        if self.motion not in MOTIONS:
            raise InputError(f"unknown motion {self.motion!r} (choose from {', '.join(MOTIONS)})")
        if self.frames < 2:
            raise InputError(f"--frames must be >= 2, got {self.frames}")
        if self.width < 16 or self.height < 16:
            raise InputError(f"--size must be at least 16x16, got {self.width}x{self.height}")
        if self.fps <= 0:
            raise InputError(f"fps must be positive, got {self.fps}")
        if self.motion == "drive" and self.scene != "corridor":
            raise InputError(f"motion 'drive' needs --scene corridor (got {self.scene!r})")
        if self.motion == "loop" and self.scene == "corridor":
            raise InputError("motion 'loop' needs --scene room or office (got 'corridor')")
        if self.blank[1] < 0 or self.blank[0] < 0:
            raise InputError(f"blank range must be non-negative, got {self.blank}")


@dataclass
class SimSequence:
    """A simulated sequence (N frames of H x W).

    ``raw`` 14-bit counts as uint16; ``depth`` float32 z-depth GT (m) at the *rendered* pixels
    (the distorted image when ``distortion`` is non-zero) and at the camera pose of that frame's
    timestamp; ``T_wc`` camera-to-world GT poses; ``timestamps`` s; ``camera`` pinhole
    intrinsics (with ``distortion`` radtan k1 k2 p1 p2 applied on top when rendering);
    ``prior_disp`` simulated relative-depth network disparity (arbitrary per-frame affine);
    ``frozen`` True where the frame repeats its predecessor (FFC). ``temperature`` noise-free
    scene temperature (degC, before PSF) when requested. A frozen frame's raw image and prior
    are the previous frame's (the network sees the same image); its pose and depth are the true
    ones at its timestamp.
    """

    raw: np.ndarray
    depth: np.ndarray
    T_wc: np.ndarray
    timestamps: np.ndarray
    camera: PinholeCamera
    prior_disp: np.ndarray
    frozen: np.ndarray
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    temperature: np.ndarray | None = None
    prior_scale: np.ndarray | None = None
    """per-frame affine (scale) actually applied"""
    ffc_events: list[tuple[int, int]] = field(default_factory=list)
    """[first, last] frozen frame"""
    scene: Scene | None = None
    figures: dict = field(default_factory=dict)


def make_camera(width: int, height: int, hfov_deg: float) -> PinholeCamera:
    """Square-pixel pinhole camera with the given horizontal FOV and a slightly off-centre
    principal point (real lenses are never exactly centred; this exercises cx, cy handling)."""
    fx = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    cx = (width - 1) / 2.0 + 0.012 * width
    cy = (height - 1) / 2.0 - 0.008 * height
    return PinholeCamera(float(fx), float(fx), float(cx), float(cy), int(width), int(height))


def radtan_distort(x: np.ndarray, y: np.ndarray, k: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV radtan (plumb-bob) distortion of normalised coordinates (k1, k2, p1, p2)."""
    k1, k2, p1, p2 = k
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def radtan_undistort(xd: np.ndarray, yd: np.ndarray, k: tuple[float, float, float, float],
                     iters: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`radtan_distort` by fixed-point iteration (vectorised); float64."""
    k1, k2, p1, p2 = k
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xd - dx) / rad
        y = (yd - dy) / rad
    return x, y


def camera_rays(camera: PinholeCamera, distortion=(0.0, 0.0, 0.0, 0.0), tile: int = 16) -> RayBundle:
    """Camera-frame rays (z = 1) through every rendered pixel centre, tile-major (see
    :class:`~tomgs_recon.simulate.scene.RayBundle`). With distortion the pixels are those of the
    distorted image (rendering through the lens)."""
    hp = -(-camera.height // tile) * tile
    wp = -(-camera.width // tile) * tile
    v, u = np.mgrid[0:hp, 0:wp].astype(np.float64)
    xd = (u - camera.cx) / camera.fx
    yd = (v - camera.cy) / camera.fy
    x, y = radtan_undistort(xd, yd, distortion) if any(distortion) else (xd, yd)
    b = make_ray_bundle(x, y, tile)
    b.height, b.width = camera.height, camera.width
    return b


def render_frame(scene: Scene, T_wc: np.ndarray, rays: RayBundle) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (temperature degC, z-depth m) images (H, W) float32 of ``scene`` seen from ``T_wc``."""
    t, sid, local = ray_cast(scene, T_wc, rays)
    o = T_wc[:3, 3].astype(np.float32)
    world = o[None, :] + t[:, None] * (T_wc[:3, :3].astype(np.float32) @ rays.dirs).T
    temp = surface_temperature(scene, sid, local, world)
    return rays.to_image(temp), rays.to_image(t)


MOVER_HALF = (0.45, 0.25, 0.3)      # m: half sizes of the moving object (a cart/car-like box)
MOVER_FROM = (-1.2, 0.15, 2.2)       # its centre in the camera frame when it enters (m) ...
MOVER_TO = (1.2, 0.15, 2.0)          # ... and when it leaves: it crosses the view left to right
MOVER_WINDOW = (0.25, 0.75)          # fraction of the sequence during which it is in front


def mover_poses(T_wc: np.ndarray) -> np.ndarray:
    """World poses (N, 4, 4) of the moving object: during MOVER_WINDOW its centre slides from
    MOVER_FROM to MOVER_TO in the frame of the camera at that time, spinning slowly about the
    vertical, so it moves in the world unlike anything static; outside the window it is parked
    far away (1e3 m, never in front of the scene)."""
    n = len(T_wc)
    a = np.clip((np.arange(n) / max(n - 1, 1) - MOVER_WINDOW[0]) / (MOVER_WINDOW[1] - MOVER_WINDOW[0]), 0, 1)
    inside = (np.arange(n) / max(n - 1, 1) >= MOVER_WINDOW[0]) & (np.arange(n) / max(n - 1, 1) <= MOVER_WINDOW[1])
    c_cam = np.asarray(MOVER_FROM)[None] * (1 - a[:, None]) + np.asarray(MOVER_TO)[None] * a[:, None]
    c_w = np.einsum("nij,nj->ni", T_wc[:, :3, :3], c_cam) + T_wc[:, :3, 3]
    out = np.tile(np.eye(4), (n, 1, 1))
    yaw = 0.8 * a
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    out[:, :3, 3] = np.where(inside[:, None], c_w, 1e3)
    return out


def mover_scene(seed: int) -> Scene:
    """A scene holding only the moving object (its walls far outside anything rendered)."""
    mat = Material("mover", 38.0, noise_amp=1.5, noise_freq=3.0, grad=-2.0, lines=(0.3, 0.0, 0.12),
                   line_width=0.03, line_dk=-3.0)
    big = 1e4
    return Scene("mover", np.full(3, -big), np.full(3, big), (0, 0, 0, 0, 0, 0),
                 [Box((0.0, 0.0, 0.0), MOVER_HALF, 0.0, 1)],
                 [], [Material("void", 20.0, noise_amp=0.0), mat], seed=int(seed))


def render_with_mover(scene: Scene, T_wc: np.ndarray, rays: RayBundle, mover: Scene,
                      T_wo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_frame` of ``scene`` with the object of ``mover`` at world pose ``T_wo``
    (z-buffer composite; the object is ray cast in its own frame)."""
    temp, z = render_frame(scene, T_wc, rays)
    T_oc = np.linalg.inv(T_wo) @ T_wc
    t, sid, local = ray_cast(mover, T_oc, rays)
    hit = rays.to_image(((sid >= 6) & (t > 0)).astype(np.float32)) > 0.5
    t_img = rays.to_image(t)
    front = hit & (t_img < z)
    if front.any():
        o = T_oc[:3, 3].astype(np.float32)
        world = o[None, :] + t[:, None] * (T_oc[:3, :3].astype(np.float32) @ rays.dirs).T
        tm = rays.to_image(surface_temperature(mover, sid, local, world))
        temp = np.where(front, tm, temp)
        z = np.where(front, t_img, z)
    return temp, z


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *key]))


def frame_times(cfg: SimConfig) -> np.ndarray:
    """Frame timestamps: t0 + i / fps with a small uniform jitter (strictly increasing)."""
    j = _rng(cfg.seed, 3).uniform(-cfg.time_jitter, cfg.time_jitter, cfg.frames)
    j = np.clip(j, -0.4 / cfg.fps, 0.4 / cfg.fps)
    j[0] = 0.0
    return cfg.t0 + np.arange(cfg.frames) / cfg.fps + j


def simulate_sequence(cfg: SimConfig, progress: Callable[[int], None] | None = None) -> SimSequence:
    """Render ``cfg.frames`` frames: scene + path + sensor + prior. ``progress(i)`` is called after
    each frame (the stage passes a progress-bar update)."""
    cfg.validate()
    n, h, w = cfg.frames, cfg.height, cfg.width
    times = frame_times(cfg)
    duration = float(times[-1] - times[0])
    scene = build_scene(cfg.scene, cfg.seed, path_length=corridor_path_length(cfg.motion, duration))
    T_wc = camera_path(scene, cfg.motion, times, cfg.seed)
    clear = scene.clearance(T_wc[:, :3, 3])
    if clear.min() < 0.2:
        raise InputError(f"simulate: camera path of scene {cfg.scene!r} seed {cfg.seed} passes "
                         f"{clear.min():.2f} m from a surface (need >= 0.2 m)")
    camera = make_camera(w, h, cfg.hfov_deg)
    dist = DEFAULT_DISTORTION if cfg.distortion else (0.0, 0.0, 0.0, 0.0)
    rays = camera_rays(camera, dist)
    frozen = ffc_schedule(n, cfg.fps, cfg.sensor, _rng(cfg.seed, 5)) if cfg.ffc else np.zeros(n, bool)
    fp: FixedPattern = fixed_pattern(h, w, cfg.sensor, _rng(cfg.seed, 7))
    p_scale, p_shift = prior_affine(n, cfg.prior, _rng(cfg.seed, 9))
    lf_a = lowfreq_field(_rng(cfg.seed, 10), h, w)
    lf_b = lowfreq_field(_rng(cfg.seed, 11), h, w)
    psf = cfg.sensor.psf_sigma_px * w / 320.0

    raw = np.empty((n, h, w), np.uint16)
    depth = np.empty((n, h, w), np.float32)
    prior = np.empty((n, h, w), np.float32)
    temps = np.empty((n, h, w), np.float32) if cfg.keep_temperature else None
    # time since the last flat-field correction (the shutter re-zeroes the offset drift)
    since_ffc = np.empty(n)
    last = float(times[0])
    for i in range(n):
        if frozen[i]:
            last = float(times[i])
        since_ffc[i] = float(times[i]) - last

    mover = mover_scene(cfg.seed) if cfg.moving_object else None
    T_wo = mover_poses(T_wc) if cfg.moving_object else None
    b0, nb = cfg.blank

    def one(i: int) -> None:
        if mover is not None:
            temp, z = render_with_mover(scene, T_wc[i], rays, mover, T_wo[i])
        else:
            temp, z = render_frame(scene, T_wc[i], rays)
        if b0 <= i < b0 + nb:          # lens covered: the sensor sees the cap, not the scene
            temp = np.full_like(temp, 22.0)
        depth[i] = z
        if temps is not None:
            temps[i] = temp
        if frozen[i]:
            return  # image and prior are copies of the previous frame (filled in below)
        raw[i] = sensor_frame(temp, fp, cfg.sensor, float(since_ffc[i]), _rng(cfg.seed, 13, i), psf)
        # the shape error of the "network" wanders slowly between two fixed fields
        a = 0.5 + 0.5 * np.sin(2 * np.pi * i / max(n, 60))
        lf = (a * lf_a + (1 - a) * lf_b).astype(np.float32)
        prior[i] = simulate_prior(1.0 / np.maximum(z, 1e-6), float(p_scale[i]), float(p_shift[i]),
                                  cfg.prior, _rng(cfg.seed, 17, i), lf)

    workers = max(1, int(cfg.workers if cfg.workers > 0 else min(2, os.cpu_count() or 1)))
    done = 0
    if workers == 1:
        for i in range(n):
            one(i)
            if progress is not None:
                progress(i)
    else:   # numpy releases the GIL in its array loops, so frames render in parallel threads
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for _ in pool.map(one, range(n)):
                if progress is not None:
                    progress(done)
                done += 1
    events: list[tuple[int, int]] = []
    for i in range(1, n):
        if frozen[i]:
            raw[i] = raw[i - 1]
            prior[i] = prior[i - 1]
            if not frozen[i - 1]:
                events.append((i, i))
            events[-1] = (events[-1][0], i)
    valid = raw[~frozen]
    lo, hi = np.percentile(valid[::max(1, len(valid) // 20)], [1, 99])
    step = np.linalg.norm(np.diff(T_wc[:, :3, 3], axis=0), axis=1)
    figures = {
        "frames": n, "size": f"{w}x{h}", "scene": cfg.scene, "motion": cfg.motion,
        "frozen_frames": int(frozen.sum()), "ffc_bursts": len(events),
        "raw_p1": int(lo), "raw_p99": int(hi), "raw_range_counts": int(hi - lo),
        "path_m": round(float(step.sum()), 3),
        "depth_min_m": round(float(depth.min()), 3), "depth_median_m": round(float(np.median(depth[::4, ::4, ::4])), 3),
        "min_clearance_m": round(float(clear.min()), 3),
        "moving_object": bool(cfg.moving_object), "blank": list(cfg.blank),
    }
    return SimSequence(raw=raw, depth=depth, T_wc=T_wc, timestamps=times, camera=camera, prior_disp=prior,
                       frozen=frozen, distortion=tuple(float(x) for x in dist), temperature=temps,
                       prior_scale=np.asarray(p_scale, np.float32), ffc_events=events, scene=scene,
                       figures=figures)
