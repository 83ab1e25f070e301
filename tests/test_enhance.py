"""Enhancement cores: Fieldscale (fixed + reference variant), Shin, baselines, quality figures."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tomgs_recon.enhance import METHODS, enhance_sequence
from tomgs_recon.enhance import fieldscale as fs
from tomgs_recon.enhance.baselines import minmax, to_three_channel
from tomgs_recon.enhance.quality import (contact_sheet, entropy, rms_local_contrast, saturated_pct,
                                         temporal_flicker)
from tomgs_recon.enhance.shin import rearrangement_lut, shin_sequence, window_indices

REAL = Path(__file__).parent / "data" / "fieldscale_real"  # MIT frames, LICENSE beside them
H, W = 128, 160


def _texture(rng, h=H, w=W, extra=0, sigma=6.0, amp=300.0):
    big = cv2.GaussianBlur(rng.normal(0, 1, (h + extra, w + extra)).astype(np.float32), (0, 0), sigma)
    return big / big.std() * amp


def _scene(seed=0, h=H, w=W, base=2500.0, noise=6.0):
    rng = np.random.default_rng(seed)
    img = base + _texture(rng, h, w) + rng.normal(0, noise, (h, w))
    return np.clip(img, 0, 65535).astype(np.uint16)


def _drift_sequence(n=30, seed=1, hot=True, drift=4.0, speed=1.5, noise=6.0):
    """Translating smooth scene + offset drift + noise (+ a moving saturated hot object)."""
    rng = np.random.default_rng(seed)
    big = _texture(rng, extra=200)
    out = []
    for i in range(n):
        x0 = int(round(i * speed))
        img = 2500 + big[50:50 + H, x0:x0 + W].copy() + drift * i
        if hot:
            cx = int(20 + i * 3) % (W - 10)
            img[40:52, cx:cx + 10] = 9000
        img += rng.normal(0, noise, (H, W))
        out.append(np.clip(img, 0, 65535).astype(np.uint16))
    return out


# ------------------------------------------------------------------------------------------
# every method: dtype / shape / range, flat and 8-bit input
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_every_method_gives_uint8_frames_of_input_shape(method):
    seq = [_scene(s) for s in range(3)]
    out = enhance_sequence(seq, method)
    assert len(out) == 3
    for o in out:
        assert o.dtype == np.uint8 and o.shape == (H, W)
        assert int(o.max()) - int(o.min()) >= 128, f"{method} uses too little of the 8-bit range"


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("kind", ["zeros", "constant", "u8", "u8_constant", "odd_size"])
def test_flat_and_8bit_input_do_not_crash(method, kind):
    if kind == "zeros":
        seq = [np.zeros((H, W), np.uint16)] * 3
    elif kind == "constant":
        seq = [np.full((H, W), 1234, np.uint16)] * 3
    elif kind == "u8":
        seq = [(_scene(s) // 20).astype(np.uint8) for s in range(3)]
    elif kind == "u8_constant":
        seq = [np.full((H, W), 77, np.uint8)] * 3
    else:  # size not divisible by the 8x8 grid
        seq = [_scene(s, 67, 91) for s in range(3)]
    out = enhance_sequence(seq, method)
    for o, i in zip(out, seq):
        assert o.dtype == np.uint8 and o.shape == i.shape
    if kind in ("zeros", "constant", "u8_constant"):
        assert all(len(np.unique(o)) == 1 for o in out), "a flat frame must stay flat"
    if kind == "u8":
        assert int(out[0].max()) - int(out[0].min()) >= 100


def test_reference_variant_and_options_run_on_flat_input():
    flat = [np.full((64, 80), 500, np.uint16)] * 2
    for o in enhance_sequence(flat, "fieldscale", reference=True, clahe=False):
        assert o.dtype == np.uint8 and not np.isnan(o.astype(float)).any()


def test_unknown_method_and_option_raise():
    with pytest.raises(ValueError, match="unknown method"):
        enhance_sequence([_scene()], "magic")
    with pytest.raises(ValueError, match="unknown option"):
        enhance_sequence([_scene()], "fieldscale", tles=3)
    with pytest.raises(ValueError, match="uint8/uint16"):
        enhance_sequence([_scene().astype(np.float32)], "minmax")


def test_three_channel_replicates_gray():
    g = enhance_sequence([_scene()], "minmax")[0]
    c = to_three_channel(g)
    assert c.shape == (H, W, 3) and all(np.array_equal(c[..., k], g) for k in range(3))


# ------------------------------------------------------------------------------------------
# Fieldscale properties
# ------------------------------------------------------------------------------------------
def _crossing_frame():
    """A cold uniform patch inside warm textured ones: LES raises its min far above its max."""
    img = _scene(3, 64, 80, base=5000, noise=20)
    img[16:24, 30:40] = 10  # exactly one 8x10 patch (row 2, col 3)
    return img


@pytest.mark.parametrize("cfg", [fs.FieldscaleConfig(), fs.FieldscaleConfig(reference=True),
                                 fs.FieldscaleConfig(iterations=0), fs.FieldscaleConfig(t_les=0),
                                 fs.FieldscaleConfig(iterations=0, t_les=400)])
def test_min_field_never_exceeds_max_field(cfg):
    frames = [_crossing_frame(), _scene(4), _drift_sequence(3)[2], np.full((H, W), 9, np.uint16)]
    for img in frames:
        fmin, fmax = fs.fieldscale_fields(img, cfg)
        assert fmin.shape == img.shape
        assert np.all(fmin <= fmax)
    if cfg.iterations == 0 and not cfg.reference and cfg.t_les < 400:
        gmin, gmax = fs.fieldscale_grids(_crossing_frame(), cfg)
        assert (gmin > gmax).any(), "test input no longer makes the grids cross"


def test_cold_extreme_is_suppressed_in_min_grid():
    img = _crossing_frame()
    gmin0, _ = fs.grid_minmax(img)
    gmin, _ = fs.fieldscale_grids(img, fs.FieldscaleConfig(iterations=0, t_les=100))
    assert gmin0[2, 3] == 10 and gmin[2, 3] > 4000
    gref, _ = fs.fieldscale_grids(img, fs.FieldscaleConfig(iterations=0, reference=True))
    assert gref[2, 3] == 10, "reference never suppresses the min grid"


def test_output_is_monotonic_in_the_input_where_fields_are_constant():
    rng = np.random.default_rng(5)
    img = rng.integers(1001, 4999, (64, 80)).astype(np.uint16)
    img[::8, ::10] = 1000  # every patch has min 1000 and max 5000 -> flat grids -> constant fields
    img[7::8, 9::10] = 5000
    cfg = fs.FieldscaleConfig(clahe=False)
    fmin, fmax = fs.fieldscale_fields(img, cfg)
    assert np.ptp(fmin) < 1e-3 and np.ptp(fmax) < 1e-3
    out = fs.fieldscale(img, cfg).ravel()
    order = np.argsort(img.ravel(), kind="stable")
    assert np.all(np.diff(out[order].astype(int)) >= 0)
    assert out.min() == 0 and out.max() == 255


def test_output_is_monotonic_per_pixel_for_fixed_fields():
    img = _scene(6)
    fmin, fmax = fs.fieldscale_fields(img, fs.FieldscaleConfig())
    prev = None
    for k in range(-600, 601, 50):
        x = np.clip(img.astype(np.int32) + k, 0, 65535).astype(np.uint16)
        o = fs.apply_gamma(fs.rescale_to_fields(x, fmin, fmax), 1.5).astype(int)
        if prev is not None:
            assert np.all(o >= prev)
        prev = o
    assert np.all(np.diff(fs.gamma_lut(1.5).astype(int)) >= 0)


def _hot_object_frame():
    img = _scene(7, base=2000, noise=4).astype(np.int32)
    img[60:72, 70:82] = 16383  # small saturated hot object (12x12 px)
    mask = np.ones(img.shape, bool)
    mask[44:88, 54:98] = False  # tiles touching the object (and its halo) excluded
    return img.astype(np.uint16), mask


def test_hot_object_does_not_crush_contrast_synthetic():
    img, mask = _hot_object_frame()
    c_fs = rms_local_contrast(fs.fieldscale(img), mask=mask)
    c_mm = rms_local_contrast(minmax(img), mask=mask)
    assert c_fs > 4 * c_mm, (c_fs, c_mm)
    # per-frame min-max leaves the rest of the frame almost flat
    assert c_mm < 3.0


def _real_frames():
    from tomgs_formats.images import read_image
    paths = sorted(REAL.glob("*.tiff"))
    if not paths:
        pytest.skip(f"{REAL}: real frames not present")
    return [read_image(p) for p in paths]


def test_local_contrast_beats_minmax_on_real_frames():
    frames = _real_frames()
    assert frames[0].dtype == np.uint16 and frames[0].shape == (512, 640)
    fs_out = enhance_sequence(frames, "fieldscale")
    for raw, o in zip(frames, fs_out):
        c_fs, c_mm = rms_local_contrast(o), rms_local_contrast(minmax(raw))
        assert c_fs > 1.8 * c_mm, (c_fs, c_mm)
        assert entropy(o) > entropy(minmax(raw))
    # add a small saturated hot object: Fieldscale keeps the rest, min-max collapses it
    raw = frames[0].copy()
    raw[100:116, 300:316] = 16383
    mask = np.ones(raw.shape, bool)
    mask[64:160, 256:352] = False
    c_fs = rms_local_contrast(fs.fieldscale(raw), mask=mask)
    c_mm = rms_local_contrast(minmax(raw), mask=mask)
    assert c_fs > 3 * c_mm, (c_fs, c_mm)


def test_sequence_mode_lowers_flicker_versus_per_frame():
    seq = _drift_sequence(30)
    f_seq = temporal_flicker(enhance_sequence(seq, "fieldscale"))
    f_pf = temporal_flicker(enhance_sequence(seq, "fieldscale", per_frame=True))
    assert f_seq < 0.5 * f_pf, (f_seq, f_pf)
    f_ref_seq = temporal_flicker(enhance_sequence(seq, "fieldscale", reference=True))
    f_ref_pf = temporal_flicker(enhance_sequence(seq, "fieldscale", reference=True, per_frame=True))
    assert f_ref_seq < f_ref_pf


def test_fixed_range_is_flicker_free_on_pure_offset_jitter():
    base = _scene(8, noise=0)
    seq = [np.clip(base.astype(int) + (60 if i % 2 else 0), 0, 65535).astype(np.uint16) for i in range(6)]
    f_fixed = temporal_flicker(enhance_sequence(seq, "fixed"))
    assert f_fixed > 1.0  # a fixed range follows the offset (no per-frame re-normalisation) ...
    assert temporal_flicker(enhance_sequence(seq, "minmax")) < 0.5  # ... min-max removes it


# ------------------------------------------------------------------------------------------
# --fieldscale-reference vs a direct step-by-step transcription of the published algorithm
# ------------------------------------------------------------------------------------------
def _transcription(img, max_diff, min_diff, iteration=7, gamma=1.5, clahe=True):
    """Loop-based transcription of the reference code's behaviour (docs/thermal.md §1.1, §1.3)."""
    h, w = img.shape
    ph, pw = h // 8, w // 8
    gmin = np.zeros((8, 8), np.uint16)
    gmax = np.zeros((8, 8), np.uint16)
    for i in range(8):
        for j in range(8):
            patch = img[i * ph:(i + 1) * ph, j * pw:(j + 1) * pw]
            gmin[i, j], gmax[i, j] = patch.min(), patch.max()

    def les(g, diff, mode):  # in place, raster order, integer grid
        for i in range(8):
            for j in range(8):
                nb = [float(g[a, b]) for a in range(i - 2, i + 3) for b in range(j - 2, j + 3)
                      if 0 <= a < 8 and 0 <= b < 8 and (a, b) != (i, j)]
                mean = sum(nb) / len(nb)
                c = float(g[i, j])
                if mode == "max" and all(c >= v for v in nb) and c - mean > diff:
                    g[i, j] = int(mean + diff)
                if mode == "min" and all(c <= v for v in nb) and mean - c > diff:
                    g[i, j] = int(mean - diff)

    les(gmax, max_diff, "max")  # quirk: both suppressions on the max grid,
    les(gmax, min_diff, "min")  # none on the min grid
    les_grid = gmax.copy()
    gmin, gmax = gmin.astype(np.float64), gmax.astype(np.float64)
    for _ in range(iteration):  # synchronous (Jacobi) message passing
        nmin, nmax = gmin.copy(), gmax.copy()
        for i in range(8):
            for j in range(8):
                cells = [(a, b) for a in range(i - 1, i + 2) for b in range(j - 1, j + 2) if 0 <= a < 8 and 0 <= b < 8]
                nmin[i, j] = min(gmin[i, j], sum(gmin[a, b] for a, b in cells) / len(cells))
                nmax[i, j] = max(gmax[i, j], sum(gmax[a, b] for a, b in cells) / len(cells))
        gmin, gmax = nmin, nmax
    fmin = cv2.resize(gmin, (w, h), interpolation=cv2.INTER_LINEAR)
    fmax = cv2.resize(gmax, (w, h), interpolation=cv2.INTER_LINEAR)
    fmin = np.where(fmin > fmax, fmax, fmin)
    x = np.clip(img.astype(np.float64), fmin, fmax)
    out = ((x - fmin) / (fmax - fmin) * 255).astype(np.uint8)
    out = (255 * (out / 255.0) ** gamma).astype(np.uint8)
    if clahe:
        out = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(out)
    return out, les_grid, fmin, fmax


def _reference_input(seed):
    img = _scene(seed, 64, 80, base=3000, noise=15).astype(np.int32)
    img[3:6, 4:7] = 9000        # hot extreme in patch (0, 0)
    img[10:12, 14:16] = 9100    # adjacent hot patch (1, 1): Gauss-Seidel order matters
    img[40:47, 50:57] = 2200    # a cold-ish patch: the max grid has a local minimum (min mode)
    img[34, 65] = 12000
    return np.clip(img, 0, 65535).astype(np.uint16)


@pytest.mark.parametrize("seed,t_les", [(10, 100), (11, 100), (12, 400), (13, 37)])
def test_reference_variant_matches_transcription(seed, t_les):
    img = _reference_input(seed)
    want, want_grid, want_fmin, want_fmax = _transcription(img, t_les, t_les)
    cfg = fs.FieldscaleConfig(t_les=t_les, reference=True)
    _, gmax = fs.grid_minmax(img)
    g = fs.les_reference_inplace(fs.les_reference_inplace(gmax, t_les, "max"), t_les, "min")
    assert g.dtype == np.uint16 and np.array_equal(g, want_grid)
    fmin, fmax = fs.fieldscale_fields(img, cfg)
    np.testing.assert_allclose(fmin, want_fmin, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fmax, want_fmax, rtol=0, atol=1e-6)
    got = fs.fieldscale(img, cfg)
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3
    got_nc = fs.fieldscale(img, fs.FieldscaleConfig(t_les=t_les, reference=True, clahe=False))
    want_nc = _transcription(img, t_les, t_les, clahe=False)[0]
    assert np.mean(got_nc != want_nc) < 1e-3
    # the default (fixed) variant is really different on this input
    assert not np.array_equal(fs.fieldscale(img, fs.FieldscaleConfig(t_les=t_les)), want)


def test_reference_les_is_gauss_seidel_not_jacobi():
    g = np.full((8, 8), 3000, np.uint16)
    g[0, 0], g[0, 1] = 9000, 9000
    gs = fs.les_reference_inplace(g, 100, "max")
    jac = fs.les_max(g, 100)
    assert gs.dtype == np.uint16
    assert gs[0, 0] == int((9000 + 3000 * 7) / 8 + 100)  # mean of 8 neighbours incl. the other hot cell
    assert gs[0, 1] != int(jac[0, 1])                    # sees the already-lowered (0, 0)


# ------------------------------------------------------------------------------------------
# Shin
# ------------------------------------------------------------------------------------------
def test_shin_window_and_rearrangement():
    assert list(window_indices(0, 10, 3)) == [0, 1, 2]
    assert list(window_indices(5, 10, 3)) == [4, 5, 6]
    assert list(window_indices(9, 10, 3)) == [7, 8, 9]
    assert list(window_indices(0, 2, 3)) == [0, 1]
    # values 0..9 once each, 10 bins: each bin gets a 0.1 share -> lut is the identity at bin tops
    v = np.linspace(0, 1, 11)
    counts = np.ones(11)
    lut = rearrangement_lut(v, counts, counts, bins=10)
    assert lut[0] == 0.0 and np.all(np.diff(lut) > 0) and lut[-1] == pytest.approx(1.0, abs=0.1)
    # a bin empty in this frame does not advance the offset (described quirk)
    fc = counts.copy()
    fc[3] = 0
    lut2 = rearrangement_lut(v, counts, fc, bins=10)
    assert lut2[4] < lut[4]


def test_shin_shares_the_window_equalisation():
    seq = _drift_sequence(6, hot=False)
    out = list(shin_sequence(seq))
    assert all(o.dtype == np.uint8 for o in out)
    f_shin = temporal_flicker(out)
    f_w1 = temporal_flicker(enhance_sequence(seq, "shin", window=1))
    assert f_shin <= f_w1 + 0.5


# ------------------------------------------------------------------------------------------
# quality figures
# ------------------------------------------------------------------------------------------
def test_quality_figures():
    flat = np.full((64, 64), 100, np.uint8)
    assert entropy(flat) == 0 and rms_local_contrast(flat) == 0 and saturated_pct(flat) == 0
    ramp = np.tile(np.arange(256, dtype=np.uint8), (4, 1))
    assert entropy(ramp) == pytest.approx(8.0)
    assert saturated_pct(ramp) == pytest.approx(100 * 2 / 256)
    checker = (np.indices((32, 32)).sum(0) % 2 * 255).astype(np.uint8)
    assert rms_local_contrast(checker) == pytest.approx(127.5)
    assert temporal_flicker([flat, flat + 10, flat]) == pytest.approx(10.0)
    sheet = contact_sheet({"a": [checker, flat], "b": [flat, checker]}, thumb_width=32)
    assert sheet.dtype == np.uint8 and sheet.shape[0] > 64 and sheet.shape[1] > 64
