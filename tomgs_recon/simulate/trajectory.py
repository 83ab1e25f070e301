"""Camera paths for the synthetic sequences, as camera-to-world poses ``T_wc`` in the conventions
of ``tomgs_recon.geometry.camera`` (camera x right, y down, z forward; world z up):

* ``smooth`` (hand-held walk), ``aggressive`` (fast pans, shake);
* ``pan``: a sustained yaw of ~100 deg/s with bursts peaking near 300 deg/s (a fast sweep of a
  room, the case where dense flow loses its confidence), on the smooth walk's positions;
* ``drive``: forward at vehicle speed (6 m/s) along the corridor (corridor scene only);
* ``revisit``: the smooth walk out and back along the same path (the second half sees again
  what the first half saw, in reverse order);
* ``loop``: a closed walk around the middle of the scene, one lap every LOOP_PERIOD_S, looking
  obliquely outwards at the walls; every term is a harmonic of the lap frequency, so each lap
  repeats the poses of the first exactly (long sequences revisit the same views again and again).

Paths are sums of sinusoids with seed-dependent phases, so they are C-infinity smooth, bounded
(they stay inside the free space of the scene) and deterministic per seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tomgs_recon.errors import InputError
from tomgs_recon.simulate.scene import Scene

MOTIONS = ("smooth", "aggressive", "pan", "drive", "revisit", "loop")


@dataclass(frozen=True)
class MotionProfile:
    """Speeds of a path. Defaults give ~0.5 m/s and ~30 deg/s pans (smooth)."""

    speed_scale: float
    """multiplies the translation frequencies"""
    yaw_amp: float
    """rad, amplitude of the panning"""
    yaw_freq: float
    """rad/s"""
    shake_rot_deg: float
    """amplitude of high-frequency rotational shake"""
    shake_trans_m: float
    """amplitude of high-frequency translational shake"""
    corridor_speed: float
    """m/s forward speed in the corridor"""


PROFILES = {
    "smooth": MotionProfile(1.0, 0.8, 0.35, 0.0, 0.0, 0.6),
    "aggressive": MotionProfile(2.2, 1.2, 1.1, 1.2, 0.006, 1.3),
    "pan": MotionProfile(1.0, 0.0, 0.0, 0.3, 0.002, 0.6),
    "drive": MotionProfile(1.0, 0.25, 0.5, 0.15, 0.004, 6.0),
    "revisit": MotionProfile(1.0, 0.8, 0.35, 0.0, 0.0, 0.6),
    "loop": MotionProfile(1.0, 0.25, 0.0, 0.0, 0.0, 0.6),
}
PAN_BASE_DEG_S = 100.0       # sustained yaw rate of ``pan``
PAN_PEAK_DEG_S = 300.0       # yaw rate at the top of each burst
PAN_BURST_PERIOD_S = 1.6     # one burst per period (raised-cosine^8 shape, ~0.35 s wide)
LOOP_PERIOD_S = 24.0         # one lap of ``loop`` (~0.5 m/s on the office's 2.5 m x 2 m ellipse)
LOOP_RADII = (0.28, 0.26)    # ellipse semi-axes of ``loop`` as fractions of the scene's width, depth
LOOP_OUTWARD_RAD = 1.0       # ``loop`` looks this far outwards from its direction of travel


def profile(motion: str) -> MotionProfile:
    if motion not in PROFILES:
        raise InputError(f"unknown motion {motion!r} (choose from {', '.join(MOTIONS)})")
    return PROFILES[motion]


def corridor_path_length(motion: str, duration: float) -> float:
    """Metres travelled along the corridor in ``duration`` seconds."""
    return profile(motion).corridor_speed * duration


def pan_yaw(t: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """Yaw angle (rad) of the ``pan`` motion at times ``t`` (s from the start): the integral of a
    rate of PAN_BASE_DEG_S plus bursts of raised-cosine^8 shape up to PAN_PEAK_DEG_S."""
    grid = np.linspace(0.0, max(float(np.max(t)), 1e-3), 4001)
    burst = np.cos(np.pi * (grid / PAN_BURST_PERIOD_S - phase)) ** 16      # = ((1 + cos) / 2)^8 shape
    rate = np.deg2rad(PAN_BASE_DEG_S + (PAN_PEAK_DEG_S - PAN_BASE_DEG_S) * burst)
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(grid))])
    return np.interp(t, grid, yaw)


def look_rotation(forward: np.ndarray, roll: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world rotations (N, 3, 3) whose z axis is ``forward`` (N, 3), y axis points
    down (as far as ``up`` allows), rotated by ``roll`` (N,) radians about the optical axis."""
    f = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    r = np.cross(f, np.asarray(up, float))
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    d = np.cross(f, r)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r2 = c * r + s * d
    d2 = -s * r + c * d
    return np.stack([r2, d2, f], axis=2)


def _axis_angle(v: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (Rodrigues)."""
    th = np.linalg.norm(v, axis=1)
    k = v / np.maximum(th, 1e-12)[:, None]
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _shake(rng: np.random.Generator, t: np.ndarray, amp: float, dims: int = 3) -> np.ndarray:
    """Sum of three sinusoids per dimension between 2 and 7 Hz (hand shake), amplitude ``amp``."""
    out = np.zeros((len(t), dims))
    for _ in range(3):
        f = rng.uniform(2.0, 7.0, dims)
        ph = rng.uniform(0, 2 * np.pi, dims)
        out += amp / 3.0 * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out


def camera_path(scene: Scene, motion: str, timestamps: np.ndarray, seed: int = 0) -> np.ndarray:
    """``T_wc`` (N, 4, 4) of the camera at ``timestamps`` (s) for ``scene`` and ``motion``."""
    prof = profile(motion)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 23]))
    t = np.asarray(timestamps, float) - float(timestamps[0])
    ph = rng.uniform(0, 2 * np.pi, 8)
    if motion == "drive" and scene.name != "corridor":
        raise InputError(f"motion 'drive' needs the corridor scene (got {scene.name!r})")
    if motion == "loop" and scene.name == "corridor":
        raise InputError("motion 'loop' needs a room or office scene (got 'corridor')")
    if motion == "revisit":      # out and back: the path reverses at half time
        t = np.minimum(t, float(t[-1]) - t) if len(t) > 1 else t
    W, D, H = scene.hi - scene.lo
    if scene.name == "corridor":
        v = prof.corridor_speed
        x = W / 2 + 0.22 * W / 2.4 * np.sin(0.6 * prof.speed_scale * t + ph[0])
        y = 1.6 + v * t
        z = 1.45 + 0.06 * np.sin(0.9 * prof.speed_scale * t + ph[1])
        yaw = np.pi / 2 + 0.35 * prof.yaw_amp * np.sin(prof.yaw_freq * 1.2 * t + ph[2])
        if motion == "pan":
            yaw = np.pi / 2 + pan_yaw(t, ph[2] / (2 * np.pi))
        pitch = -0.06 + 0.06 * np.sin(0.5 * prof.yaw_freq * t + ph[3])
    elif motion == "loop":
        a = 2 * np.pi * t / LOOP_PERIOD_S + ph[0]
        x = W / 2 + LOOP_RADII[0] * W * np.cos(a)
        y = D / 2 + LOOP_RADII[1] * D * np.sin(a)
        z = 1.35 + 0.1 * np.sin(2 * a + ph[2])
        heading = np.arctan2(LOOP_RADII[1] * D * np.cos(a), -LOOP_RADII[0] * W * np.sin(a))
        yaw = heading - LOOP_OUTWARD_RAD + prof.yaw_amp * np.sin(3 * a + ph[4])
        pitch = -0.12 + 0.08 * np.sin(2 * a + ph[5])
    else:
        s = prof.speed_scale
        x = W / 2 + 0.15 * W * np.sin(0.45 * s * t + ph[0])
        y = D / 2 + 0.13 * D * np.sin(0.37 * s * t + ph[1])
        z = 1.35 + 0.12 * np.sin(0.6 * s * t + ph[2])
        yaw = ph[3] + prof.yaw_amp * np.sin(prof.yaw_freq * t + ph[4]) + 0.15 * prof.yaw_freq * t
        if motion == "pan":
            yaw = ph[3] + pan_yaw(t, ph[4] / (2 * np.pi))
        pitch = -0.12 + 0.1 * np.sin(0.5 * prof.yaw_freq * t + ph[5])
    roll = 0.03 * np.sin((2 * np.pi * t / LOOP_PERIOD_S if motion == "loop" else 0.7 * t) + ph[6])
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    R = look_rotation(fwd, roll)
    pos = np.stack([x, y, z], axis=1)
    if prof.shake_rot_deg > 0:
        R = R @ _axis_angle(_shake(rng, t, np.deg2rad(prof.shake_rot_deg)))
        pos = pos + _shake(rng, t, prof.shake_trans_m)
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = pos
    T[:, 3, 3] = 1.0
    return T
