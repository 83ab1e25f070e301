"""Uncooled microbolometer sensor model (temperature -> 14-bit counts) and the simulated
monocular depth prior (how a relative-depth network errs).

Sensor chain per frame (all vectorised over the image):

1. optics PSF (Gaussian blur of the temperature image),
2. radiometric response: Planck-shaped counts curve ``S(T) = R / (exp(B/T) - F) - O``
   (FLIR form and MS2 constants, docs/thermal.md §3), rescaled to ``counts_per_kelvin`` at
   20 degC around ``offset_counts`` -> low contrast (a few hundred counts of scene range),
3. per-pixel gain (PRNU) and cos^4-like vignetting on the scene signal,
4. fixed-pattern offsets: column stripes + per-pixel offsets, and a radial housing "bowl",
5. slow offset drift (global + spatially smooth), reset by each flat-field correction (FFC),
6. temporal noise (white per pixel + per-row), quantisation, clip to [0, 2^14 - 1].

During an FFC the shutter closes and the camera repeats its last frame: those frames are
*frozen* (bit-identical copies), as real cameras do (RRXIO README, thermalvis #13).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

# Planck-form counts curve constants (MS2 utils.py, docs/thermal.md §3).
PLANCK_R, PLANCK_B, PLANCK_F, PLANCK_O = 380747.0, 1428.0, 1.0, -88.539
MAX_COUNT = (1 << 14) - 1


@dataclass
class SensorConfig:
    """Microbolometer model parameters (counts are 14-bit digital numbers).

    Defaults are this project's choices: ~18 counts/K around 7000 counts at 20 degC gives an
    indoor scene range of a few hundred counts; FPN of a couple of counts as left after a factory
    NUC; an FFC every ~3 s freezing ~0.3 s (real cameras run FFC every few minutes or on
    temperature change; the interval is compressed so that short sequences contain bursts; RRXIO
    README notes the NUC gaps).

    Temporal noise (white 0.86 + row 0.26 counts = NETD 50 mK, see :attr:`netd_mk`) follows the
    FLIR Boson datasheet ("as low as < 40 mK", < 50 mK for most configurations) and the bundled
    real frames: ``bench/sensor_noise.py`` measures noise / scene range 0.0033 on them at
    320x256 and 0.0039 here (the noisier 116 mK core of ``samples/``, white 2.0 + row 0.6 counts,
    gives 0.0079: 2.4x noisier than the real camera). :meth:`with_netd` rescales both for another core.
    """

    counts_per_kelvin: float = 18.0
    """radiometric gain: counts per kelvin of scene temperature"""
    offset_counts: float = 7000.0
    """counts at the scene's reference temperature"""
    psf_sigma_px: float = 0.7
    """at 320 px width; scales with the width"""
    pixel_gain_sigma: float = 0.012
    """fixed per-pixel gain spread (fraction)"""
    pixel_offset_sigma: float = 1.5
    """fixed per-pixel offset spread (counts)"""
    column_sigma: float = 2.0
    """fixed per-column offset spread (counts; the stripes of uncooled cores)"""
    row_noise_sigma: float = 0.26
    """counts, one value per row and frame"""
    temporal_sigma: float = 0.86
    """counts, white per pixel and frame"""
    vignette_gain: float = 0.08
    """fractional signal loss at the corners"""
    vignette_offset: float = 35.0
    """counts of the housing bowl at the corners"""
    drift_rate: float = 12.0
    """counts per second of global offset drift"""
    drift_smooth_amp: float = 15.0
    """counts of spatially smooth drift (grows between FFCs)"""
    ffc_interval_s: float = 3.0
    """seconds between flat-field corrections (frozen-frame bursts)"""
    ffc_first_s: float = 1.0
    """time of the first flat-field correction (s)"""
    ffc_frames: tuple[int, int] = (8, 13)
    """min, max frozen frames per FFC burst"""

    @property
    def netd_mk(self) -> float:
        """Noise-equivalent temperature difference of the temporal noise (white + row), mK."""
        return 1000.0 * float(np.hypot(self.temporal_sigma, self.row_noise_sigma)) / self.counts_per_kelvin

    def with_netd(self, netd_mk: float) -> "SensorConfig":
        """A copy whose temporal noise (white and row, in their current proportion) has the given
        NETD in mK (0 = a noise-free sensor)."""
        if netd_mk < 0:
            raise ValueError(f"NETD must be >= 0 mK, got {netd_mk}")
        white, row = self.temporal_sigma, self.row_noise_sigma
        if np.hypot(white, row) <= 0:      # a noise-free config: take the default white/row split
            white, row = SensorConfig.temporal_sigma, SensorConfig.row_noise_sigma
        f = netd_mk * self.counts_per_kelvin / 1000.0 / float(np.hypot(white, row))
        return replace(self, temporal_sigma=white * f, row_noise_sigma=row * f)


def planck_counts(temp_c: np.ndarray) -> np.ndarray:
    """Radiometric counts curve ``S(T) = R / (exp(B / T) - F) - O`` with T in kelvin (FLIR
    Planck form, docs/thermal.md §3)."""
    Tk = np.asarray(temp_c, np.float64) + 273.15
    return PLANCK_R / (np.exp(PLANCK_B / Tk) - PLANCK_F) - PLANCK_O


def temperature_to_counts(temp_c: np.ndarray, counts_per_kelvin: float, offset_counts: float) -> np.ndarray:
    """Ideal (noise-free, uniform) counts: the Planck curve scaled to ``counts_per_kelvin`` at
    20 degC and shifted to ``offset_counts`` there (float32)."""
    s20 = planck_counts(20.0)
    slope = (planck_counts(20.5) - planck_counts(19.5))
    gain = counts_per_kelvin / slope
    return (offset_counts + gain * (planck_counts(temp_c) - s20)).astype(np.float32)


def ffc_schedule(n: int, fps: float, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """Frozen-frame mask (N,) bool: bursts of ``cfg.ffc_frames`` frames every ~``ffc_interval_s``.
    The first frame of the sequence is never frozen (it has nothing to repeat)."""
    frozen = np.zeros(n, bool)
    t = cfg.ffc_first_s * rng.uniform(0.8, 1.2)
    while True:
        start = int(round(t * fps))
        if start >= n:
            break
        length = int(rng.integers(cfg.ffc_frames[0], cfg.ffc_frames[1] + 1))
        frozen[max(start, 1):min(start + length, n)] = True
        t += cfg.ffc_interval_s * rng.uniform(0.8, 1.2) + length / fps
    return frozen


@dataclass
class FixedPattern:
    """Per-sequence sensor non-uniformity maps (float32, (H, W))."""

    gain: np.ndarray
    offset: np.ndarray
    bowl: np.ndarray
    vignette: np.ndarray
    smooth_drift: np.ndarray


def _smooth_field(rng: np.random.Generator, h: int, w: int, cells: int = 4) -> np.ndarray:
    """Zero-mean, unit-std spatially smooth random field (bicubic upsampled coarse grid)."""
    g = rng.standard_normal((cells, cells + 1)).astype(np.float32)
    f = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return (f - f.mean()) / max(float(f.std()), 1e-6)


def fixed_pattern(h: int, w: int, cfg: SensorConfig, rng: np.random.Generator) -> FixedPattern:
    """Draw the fixed-pattern noise: column stripes + per-pixel offset, per-pixel gain,
    radial housing bowl, vignetting gain and the shape of the between-FFC drift."""
    col = rng.standard_normal(w).astype(np.float32) * cfg.column_sigma
    off = rng.standard_normal((h, w)).astype(np.float32) * cfg.pixel_offset_sigma + col[None, :]
    gain = 1.0 + rng.standard_normal((h, w)).astype(np.float32) * cfg.pixel_gain_sigma
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    cx, cy = rng.uniform(-0.05, 0.05, 2)
    r2b = ((u / (w - 1) - 0.5 - cx) ** 2 + (v / (h - 1) - 0.5 - cy) ** 2) * 2.0
    bowl = cfg.vignette_offset * r2b.astype(np.float32)
    vign = (1.0 - cfg.vignette_gain * r2 * r2).astype(np.float32)  # cos^4-like falloff
    sd = _smooth_field(rng, h, w) * cfg.drift_smooth_amp
    return FixedPattern(gain, off, bowl, vign, sd)


def psf_blur(temp: np.ndarray, sigma_px: float) -> np.ndarray:
    """Optics point-spread function: separable Gaussian blur (reflect border)."""
    if sigma_px <= 0:
        return temp
    k = int(2 * np.ceil(3 * sigma_px) + 1)
    return cv2.GaussianBlur(temp, (k, k), sigma_px, borderType=cv2.BORDER_REFLECT)


def sensor_frame(temp_c: np.ndarray, fp: FixedPattern, cfg: SensorConfig, since_ffc_s: float,
                 rng: np.random.Generator, psf_sigma_px: float) -> np.ndarray:
    """One raw 14-bit frame (uint16) from a noise-free temperature image (degC, (H, W)).

    ``since_ffc_s`` is the time since the last FFC (or since the start when there was none): the
    offset drift caused by the warming housing grows with it and an FFC removes it.
    """
    h, w = temp_c.shape
    ideal = temperature_to_counts(psf_blur(temp_c.astype(np.float32), psf_sigma_px),
                                  cfg.counts_per_kelvin, cfg.offset_counts)
    signal = (ideal - cfg.offset_counts) * fp.gain * fp.vignette
    drift = cfg.drift_rate * since_ffc_s  # housing warms -> offset creeps; an FFC re-zeroes it
    smooth = fp.smooth_drift * min(since_ffc_s / max(cfg.ffc_interval_s, 1e-3), 1.5)
    noise = rng.standard_normal((h, w)).astype(np.float32) * cfg.temporal_sigma
    rows = rng.standard_normal((h, 1)).astype(np.float32) * cfg.row_noise_sigma
    raw = cfg.offset_counts + signal + fp.offset + fp.bowl + np.float32(drift) + smooth + noise + rows
    return np.clip(np.rint(raw), 0, MAX_COUNT).astype(np.uint16)


# ------------------------------------------------------------------------------------------
# Monocular depth prior
# ------------------------------------------------------------------------------------------
@dataclass
class PriorConfig:
    """Simulated relative-depth network output (disparity, arbitrary affine per frame).

    A relative-depth network (e.g. Depth Anything) is right up to an unknown scale and shift of
    inverse depth per frame, smooths depth edges, and has low-frequency shape errors that wander
    slowly between frames. Defaults are chosen so an affine fit explains > 95 % of the variance.
    """

    blur_frac: float = 0.01
    """Gaussian blur sigma as a fraction of the image width"""
    lowfreq_amp: float = 0.05
    """relative amplitude of the smooth multiplicative shape error"""
    noise_frac: float = 0.005
    """correlated noise, fraction of the frame's median disparity"""
    noise_blur_px: float = 2.0
    """correlation length of that noise (networks output smooth maps)"""
    scale_range: tuple[float, float] = (2.0, 6.0)
    """range of the prior's unknown scale (drawn per sequence)"""
    scale_walk: float = 0.15
    """log-scale wander over the sequence (std)"""
    shift_frac: tuple[float, float] = (0.05, 0.3)
    """shift as a fraction of scaled median disp"""


def _walk(rng: np.random.Generator, n: int, smooth: float = 15.0) -> np.ndarray:
    """Smooth zero-mean unit-std random walk over ``n`` frames (Gaussian-filtered white noise)."""
    x = rng.standard_normal(n + 60)
    k = np.exp(-0.5 * (np.arange(-45, 46) / smooth) ** 2)
    y = np.convolve(x, k / k.sum(), mode="same")[30:30 + n]
    return (y - y.mean()) / max(float(y.std()), 1e-9) if n > 1 else np.zeros(n)


def prior_affine(n: int, cfg: PriorConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (scale, shift-fraction) of the simulated prior, smooth over the sequence."""
    s0 = rng.uniform(*cfg.scale_range)
    scale = s0 * np.exp(cfg.scale_walk * _walk(rng, n))
    lo, hi = cfg.shift_frac
    shift = lo + (hi - lo) * (0.5 + 0.5 * np.tanh(_walk(rng, n)))
    return scale, shift


def simulate_prior(disp: np.ndarray, scale: float, shift_frac: float, cfg: PriorConfig,
                   rng: np.random.Generator, lowfreq: np.ndarray) -> np.ndarray:
    """Prior disparity = scale * (blur(disp) * (1 + lowfreq) + noise) + shift (float32, > 0).

    ``disp`` true inverse depth (H, W); ``lowfreq`` a smooth unit field of the frame's shape error.
    """
    h, w = disp.shape
    d = disp.astype(np.float32)
    b = psf_blur(d, cfg.blur_frac * w)
    med = float(np.median(d[d > 0])) if (d > 0).any() else 1.0
    n = psf_blur(rng.standard_normal((h, w)).astype(np.float32), cfg.noise_blur_px)
    n *= np.float32(cfg.noise_frac * med / max(float(n.std()), 1e-9))
    out = scale * (b * (1.0 + cfg.lowfreq_amp * lowfreq) + n) + shift_frac * scale * med
    return np.maximum(out, 1e-6).astype(np.float32)


def lowfreq_field(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Smooth unit-std field for the prior's shape error."""
    return _smooth_field(rng, h, w, cells=3)


def corrupt_prior(prior: np.ndarray, bias: float = 0.0, noise: float = 0.0, shift: float = 0.0,
                  seed: int = 0) -> np.ndarray:
    """A worse monocular prior (N, H, W) made from a simulated one, to test that depth fusion
    copes with what a network gives on thermal frames: a smooth multiplicative shape error of
    relative amplitude ``bias`` (one field per sequence drifting slowly into a second), pixel
    noise of ``noise`` x the frame's median disparity (2-px correlation) and an added shift of
    ``shift`` x the median (negative: a shift of the wrong sign). Values <= 0 become 1e-6 (no
    prior there)."""
    p = np.asarray(prior, dtype=np.float32)
    n, h, w = p.shape
    rng = np.random.default_rng(seed)
    f0, f1 = lowfreq_field(rng, h, w), lowfreq_field(rng, h, w)
    out = np.empty_like(p)
    for i in range(n):
        a = i / max(n - 1, 1)
        field = (1 - a) * f0 + a * f1
        med = float(np.median(p[i][p[i] > 1e-6])) if (p[i] > 1e-6).any() else 1.0
        e = psf_blur(rng.standard_normal((h, w)).astype(np.float32), 2.0)
        e *= np.float32(noise * med / max(float(e.std()), 1e-9))
        out[i] = p[i] * (1.0 + bias * field) + e + shift * med
    return np.where(out > 1e-6, out, 1e-6).astype(np.float32)
