"""Solid (3-D) temperature textures for the synthetic scenes: hashed value noise, fBm, tiles, blobs.

Textures are functions of the *world* point that a ray hits, so every view of a surface sees the
same temperature there (view-consistent by construction, which the geometric tests rely on).
Everything is vectorised over points; no loops over pixels (only over octaves / blobs).
"""
from __future__ import annotations

import numpy as np

_N = 64                      # lattice table period (cells) per axis
_MASK = _N - 1
_TABLES: dict[int, np.ndarray] = {}


def lattice_table(seed: int) -> np.ndarray:
    """Random lattice values in [-1, 1), a flat float32 table of 64^3 entries (cached per seed)."""
    seed = int(seed) & 0xFFFFFFFF
    tab = _TABLES.get(seed)
    if tab is None:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 97]))
        tab = rng.uniform(-1.0, 1.0, _N ** 3).astype(np.float32)
        if len(_TABLES) > 16:
            _TABLES.clear()
        _TABLES[seed] = tab
    return tab


def value_noise3(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 3-D value noise in [-1, 1] at points ``p`` (3, M) (component-first): quintic-faded
    trilinear interpolation of random lattice values (C2-continuous, band-limited near frequency
    1 per unit; the lattice repeats every 64 units)."""
    tab = lattice_table(seed)
    ws, idx = [], []
    for ax, shift in enumerate((12, 6, 0)):
        c = np.asarray(p[ax], dtype=np.float32)
        f = np.floor(c)
        r = c - f
        ws.append(r * r * r * (r * (r * np.float32(6.0) - np.float32(15.0)) + np.float32(10.0)))
        i = f.astype(np.int64)
        idx.append(((i & _MASK) << shift, ((i + 1) & _MASK) << shift))
    wx, wy, wz = ws
    (x0, x1), (y0, y1), (z0, z1) = idx

    def lerp_x(yy: np.ndarray, zz: np.ndarray) -> np.ndarray:
        yz = yy | zz
        c0 = tab.take(x0 | yz)
        return c0 + wx * (tab.take(x1 | yz) - c0)

    a00, a10, a01, a11 = lerp_x(y0, z0), lerp_x(y1, z0), lerp_x(y0, z1), lerp_x(y1, z1)
    b0 = a00 + wy * (a10 - a00)
    b1 = a01 + wy * (a11 - a01)
    return b0 + wz * (b1 - b0)


def fbm3(p: np.ndarray, octaves: int = 4, lacunarity: float = 2.0, gain: float = 0.5, seed: int = 0) -> np.ndarray:
    """Fractional Brownian motion: sum of ``octaves`` value-noise layers, frequency x``lacunarity``
    and amplitude x``gain`` per layer, divided by ``FBM_STD`` so the result has unit standard
    deviation (multi-scale smooth noise). ``p`` is (3, M), component-first."""
    p = np.asarray(p, dtype=np.float32)
    total = np.zeros(p.shape[1:], np.float32)
    amp, norm, freq = 1.0, 0.0, 1.0
    for k in range(octaves):
        # offset each octave so lattice points of different octaves never coincide
        q = p * np.float32(freq) + np.float32(17.31 * k + 0.5)
        total += np.float32(amp) * value_noise3(q, seed + 101 * k)
        norm += amp
        amp *= gain
        freq *= lacunarity
    return total / np.float32(norm * FBM_STD)


FBM_STD = 0.24   # empirical std of the normalised octave sum (value noise std ~0.41)


def grid_lines(coord: np.ndarray, period: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Soft indicator (0..1) of lines of ``width`` repeating every ``period`` along ``coord``
    (tile grout, radiator fins, panel seams). ``period`` <= 0 disables (returns 0)."""
    per = np.where(period > 0, period, 1.0).astype(np.float32)
    fr = coord / per
    d = np.abs(fr - np.round(fr)) * per  # distance to the nearest line centre, metres
    half = np.maximum(width, 1e-6) * 0.5
    on = np.clip(1.5 - d / half, 0.0, 1.0)  # 1 inside, linear ramp over half a width outside
    return np.where(period > 0, on, 0.0).astype(np.float32)


def gaussian_blobs(p: np.ndarray, centres: np.ndarray, sigmas: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """Sum of isotropic 3-D Gaussian warm/cold spots (K) at points ``p`` (M, 3): heat plumes
    above radiators, sun patches, a person's warm footprint. Loops over blobs, not points."""
    out = np.zeros(p.shape[0], np.float32)
    for c, s, a in zip(centres, sigmas, amps):
        d2 = np.sum((p - c.astype(np.float32)) ** 2, axis=1)
        out += np.float32(a) * np.exp(-d2 / np.float32(2.0 * s * s))
    return out
