"""Radiometric mapping: the sequence-wide normalisation, temperature calibration, per-frame global
drift terms, the enhancement of renders, and the held-out rule end to end (a held-out frame's pixels
never reach its own render)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from tomgs_formats.radiometry import read_radiometry, write_radiometry
from tomgs_recon.enhance.pipeline import EnhanceOptions, enhance_replaced, iter_enhance
from tomgs_recon.mapping.radiometry import (Radiometry, colormap, fit_gain_offset, fit_normalisation,
                                            two_point_calibration)


def test_normalisation_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(6800, 7400, (12, 16)).astype(np.uint16) for _ in range(5)]
    rad = fit_normalisation(frames, margin=0.1)
    pooled = np.concatenate([f.ravel() for f in frames]).astype(np.float64)
    lo, hi = np.percentile(pooled, [0.5, 99.5])
    assert rad.lo == pytest.approx(lo - 0.1 * (hi - lo)) and rad.hi == pytest.approx(hi + 0.1 * (hi - lo))
    v = rad.normalise(frames[2])
    assert v.dtype == np.float32 and 0.0 < v.min() and v.max() < 1.0   # the margin leaves room
    np.testing.assert_allclose(rad.to_counts(v), frames[2], atol=2e-3 * rad.span)
    np.testing.assert_allclose(rad.normalise(rad.to_counts(np.array([0.0, 0.37, 1.0]))), [0.0, 0.37, 1.0], atol=1e-6)
    # the file round trip keeps every field
    cal = rad.with_calibration(0.04, 12.5)
    write_radiometry(tmp_path / "r.json", "radiometric", cal.to_dict())
    target, doc = read_radiometry(tmp_path / "r.json")
    assert target == "radiometric" and Radiometry(**doc) == cal
    assert read_radiometry(tmp_path / "absent.json") == ("enhanced", None)
    (tmp_path / "bad.json").write_text(json.dumps({"target": "radiometric", "lo": 5, "hi": 1}))
    from tomgs_recon.errors import InputError
    with pytest.raises(InputError, match="bad.json"):
        read_radiometry(tmp_path / "bad.json")
    with pytest.raises(ValueError):
        Radiometry(10.0, 10.0)


def test_kelvin_conversion_and_two_point_calibration():
    rad = Radiometry(6000.0, 8000.0)
    assert not rad.calibrated
    with pytest.raises(ValueError, match="calibration"):
        rad.to_kelvin(7000)
    tl = rad.with_calibration(0.01, 0.0)          # FLIR TLinear-style: counts are centikelvin
    assert tl.to_kelvin(29315) == pytest.approx(293.15)
    # two surfaces of known temperature give the line through them
    slope, off = two_point_calibration(7000.0, 293.15, 7180.0, 303.15)
    assert slope == pytest.approx(10.0 / 180.0) and off == pytest.approx(293.15 - 7000.0 * 10.0 / 180.0)
    cal = rad.with_calibration(slope, off)
    np.testing.assert_allclose(cal.to_kelvin([7000.0, 7180.0, 7090.0]), [293.15, 303.15, 298.15])
    for bad in ((7000, 293, 7000, 300), (7000, 300, 7100, 290), (7000, np.nan, 7100, 300)):
        with pytest.raises(ValueError):
            two_point_calibration(*bad)
    with pytest.raises(ValueError):
        Radiometry(0.0, 1.0, kelvin_per_count=-0.01)
    # the command line and the stage option
    from tomgs_cli.cmd_map import _two_point
    from tomgs_recon.errors import InputError
    from tomgs_recon.stages.map import MapStageConfig, calibration
    assert _two_point("7000:293.15,7180:303.15") == (7000.0, 293.15, 7180.0, 303.15)
    with pytest.raises(ValueError, match="two-point"):
        _two_point("7000:293.15")
    assert calibration(MapStageConfig(two_point=(7000, 293.15, 7180, 303.15))) == pytest.approx((slope, off))
    assert calibration(MapStageConfig(kelvin_per_count=0.01, kelvin_offset=1.5)) == (0.01, 1.5)
    assert calibration(MapStageConfig()) == (None, 0.0)
    with pytest.raises(InputError, match="two-point"):
        calibration(MapStageConfig(two_point=(7000, 300, 7000, 300)))
    with pytest.raises(InputError, match="kelvin-per-count"):
        MapStageConfig(kelvin_per_count=0.0).check()


def test_gain_offset_fit_and_colormaps():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (20, 30))
    assert fit_gain_offset(x, 1.3 * x - 0.2) == pytest.approx((1.3, -0.2))
    m = x > 0.5
    assert fit_gain_offset(x, np.where(m, 0.7 * x + 0.1, 5.0), m) == pytest.approx((0.7, 0.1))
    for name in ("gray", "inferno", "ironbow", "turbo"):
        c = colormap(np.linspace(-0.5, 1.5, 9), name)
        assert c.shape == (9, 3) and c.min() >= 0 and c.max() <= 1
        lum = c.mean(axis=1)
        assert lum[-1] > lum[0]          # hot is bright
    np.testing.assert_allclose(colormap([0.25], "gray"), [[0.25, 0.25, 0.25]])
    with pytest.raises(ValueError, match="colormap"):
        colormap([0.5], "rainbowish")


class _Guarded:
    """Frames whose ``forbidden`` entries raise when read."""

    def __init__(self, frames, forbidden):
        self.frames, self.forbidden = frames, set(forbidden)

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        if i in self.forbidden:
            raise AssertionError(f"frame {i} was read")
        return self.frames[i]


def test_enhancing_renders_never_reads_the_replaced_frames():
    rng = np.random.default_rng(2)
    frames = [(7000 + 200 * rng.random((32, 40)) + 3 * k).astype(np.uint16) for k in range(12)]
    renders = {5: (frames[5] + 7).astype(np.uint16), 10: frames[10] // 2 + 3500}
    opts = EnhanceOptions()
    out = enhance_replaced(_Guarded(frames, renders), renders, "fieldscale", opts)
    swapped = [renders.get(i, f) for i, f in enumerate(frames)]
    ref = list(iter_enhance(swapped, "fieldscale", opts))
    assert set(out) == {5, 10}
    for i in out:
        np.testing.assert_array_equal(out[i], ref[i])


def test_global_drift_terms_recover_known_gain_offset():
    """Frames = (1 + a_k) * image + b_k with known a_k, b_k: the mapper's per-frame global terms
    (centred over the keyframes) recover them, and the map keeps the image itself."""
    from tests.test_map_mapper import _backend, _sequence
    from tomgs_recon.mapping.appearance import AppearanceConfig
    from tomgs_recon.mapping.mapper import MapConfig, train_map

    torch.manual_seed(0)
    img, depth, T_cw, cam, _ = _sequence(n=16, w=64, h=48)
    kf = [i for i in range(len(img)) if i % 5 != 0][::2]
    k = np.arange(len(kf))
    a = 0.12 * np.sin(1.3 * k)
    b = 0.08 * np.cos(0.9 * k)
    a, b = a - a.mean(), b - b.mean()
    toned = np.stack([(1 + a[j]) * img[i] + b[j] for j, i in enumerate(kf)]).astype(np.float32)
    cfg = MapConfig(backend=_backend(), init_iterations=60, iters_per_keyframe=10, final_iterations=150,
                    views_per_iter=2, random_past=1, densify_every=30, densify_from=20,
                    spawn_downsample_first=4, spawn_downsample=8, coarse_factor=1, covis_filter=False,
                    # a short schedule: larger steps than the default's
                    appearance=AppearanceConfig(model="global", weight=0.01, global_lr=5e-3))
    _, log = train_map(toned, T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg, progress=False)
    used = log["keyframes_used"]
    assert len(used) == len(kf)
    app = log["appearance"]
    assert app.shape[1:] == (2, 1, 1)
    ga, gb = app[used, 0, 0, 0], app[used, 1, 0, 0]
    # (1 + a_k) g + b_k with the map g absorbing the mean: the deviations are recovered
    assert np.abs(ga - a[used]).max() < 0.03, (ga, a[used])
    assert np.abs(gb - b[used]).max() < 0.02, (gb, b[used])
    assert np.corrcoef(ga, a[used])[0, 1] > 0.95 and np.corrcoef(gb, b[used])[0, 1] > 0.95


def test_camera_fixed_drift_shape_is_learned():
    """Frames = image + c_k * D(u) with a camera-fixed shape D and growing amplitudes c_k: the
    drift channel leaves its start (amplitude x shape, both zero, has no gradient) and its
    amplitudes follow c_k."""
    from tests.test_map_mapper import _backend, _sequence
    from tomgs_recon.mapping.appearance import AppearanceConfig
    from tomgs_recon.mapping.mapper import MapConfig, train_map

    torch.manual_seed(0)
    img, depth, T_cw, cam, _ = _sequence(n=16, w=64, h=48)
    kf = [i for i in range(len(img)) if i % 5 != 0][::2]
    shape = np.broadcast_to(np.linspace(-1.0, 1.0, 64, dtype=np.float32), (48, 64))
    c = np.linspace(-0.08, 0.08, len(kf))
    drifted = np.stack([img[i] + c[j] * shape for j, i in enumerate(kf)]).astype(np.float32)
    cfg = MapConfig(backend=_backend(), init_iterations=60, iters_per_keyframe=10, final_iterations=150,
                    views_per_iter=2, random_past=1, densify_every=30, densify_from=20,
                    spawn_downsample_first=4, spawn_downsample=8, coarse_factor=1, covis_filter=False,
                    appearance=AppearanceConfig(model="global", weight=0.01, global_lr=5e-3, lr=5e-3,
                                                sensor_field_px=16, gain_weight=100.0))
    _, log = train_map(drifted, T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg, progress=False)
    used = log["keyframes_used"]
    field, amp = log["sensor_field"], log["sensor_drift"][used]
    # the learned shape x amplitude, as the render applies it, against the true drift per frame
    learned = np.stack([a * field[2] for a in amp])
    cells = np.stack([c[j] * shape.reshape(3, 16, 4, 16).mean(axis=(1, 3)) for j in used])
    assert np.abs(amp).max() > 1e-3, amp
    assert np.corrcoef(learned.ravel(), (cells - cells.mean(0)).ravel())[0, 1] > 0.8


def test_uncovered_render_pixels_are_filled_from_covered_ones():
    """A strip the map does not cover (alpha < 0.5) takes the values of the covered pixels beside
    it instead of compositing towards 0; covered pixels are left unchanged."""
    from tomgs_recon.mapping.radiometry import fill_uncovered

    v = np.tile(np.linspace(0.4, 0.6, 80, dtype=np.float32), (64, 1))
    alpha = np.ones_like(v)
    alpha[:, :3] = np.array([0.1, 0.3, 0.45])   # a border strip past what the mapping views saw
    rendered = v * alpha                        # composited over a background of 0
    out = fill_uncovered(rendered, alpha)
    assert np.array_equal(out[:, 3:], rendered[:, 3:])
    assert np.abs(out[:, :3] - v[:, :3]).max() < 0.02   # was 0.36 below the surface's value
    assert np.array_equal(fill_uncovered(rendered, np.ones_like(v)), rendered)


# --- the map/render/eval stages on 16-bit raw frames ------------------------------------------
def _radiometric_workspace(root, n=26):
    """A workspace with 16-bit raw frames, ground-truth poses and tracked depth (keyframes every
    other frame), enhanced frames from `tomgs enhance`."""
    from tests.test_map_mapper import _sequence
    from tomgs_formats.depthmaps import write_depth
    from tomgs_formats.frames import FrameRecord, write_camera, write_frames
    from tomgs_formats.images import write_png
    from tomgs_formats.trajectory import write_tum
    from tomgs_formats.workspace import Workspace, frame_stem
    from tomgs_recon.stages import enhance

    _, depth, _, cam, s = _sequence(n=n, w=64, h=48)
    ws = Workspace(root)
    frames = [FrameRecord(i, f"{frame_stem(i)}.png", float(s.timestamps[i])) for i in range(n)]
    write_frames(ws, frames)
    write_camera(ws, cam)
    for i in range(n):
        write_png(ws.raw_frame(i), s.raw[i])
    enhance.run(ws, enhance.EnhanceConfig())
    kfs = [i for i in range(1, n, 2)]
    write_tum(ws.trajectory_txt, s.timestamps, s.T_wc)
    ws.keyframes_json.write_text(json.dumps({"keyframes": [{"index": k, "name": frames[k].name} for k in kfs]}))
    for k in kfs:
        write_depth(ws.tracking_depth_dir / f"{frame_stem(k)}.npy", depth[k], preview=False)
    return ws, s


def test_heldout_pixels_never_reach_their_render(tmp_path, monkeypatch):
    """Perturbing a held-out frame's raw pixels changes neither what the map trains on (images,
    normalisation, fixed pattern) nor that frame's renders (16-bit counts and the enhanced 8-bit
    render, whose tone statistics come from the other frames and the renders)."""
    from tests.test_map_mapper import _stage_cfg
    from tomgs_formats.images import read_image, write_png
    import tomgs_recon.stages.map as stage
    from tomgs_recon.stages import eval as ev
    from tomgs_recon.stages.render import RenderConfig, run as render_run

    ws, _ = _radiometric_workspace(tmp_path / "ws")
    seen = []
    real = stage.train_map

    def spy(images, *a, **kw):   # the stage's view source, read in full here
        seen.append(np.stack([np.array(images.image(i), copy=True) for i in range(images.n)]))
        return real(images, *a, **kw)

    monkeypatch.setattr(stage, "train_map", spy)
    cfg = _stage_cfg()
    cfg.target = "radiometric"
    cfg.kelvin_per_count = 1.0 / 18.0
    cfg.kelvin_offset = 293.15 - 7000.0 / 18.0
    res = stage.run(ws, cfg)
    assert res.figures["target"] == "radiometric"
    target, doc = read_radiometry(ws.radiometry_json)
    assert target == "radiometric" and doc["kelvin_per_count"] == pytest.approx(1 / 18)
    assert ws.nuc_pattern_npy.exists()          # 26 frames - 6 held out >= the NUC's 20
    render_run(ws, RenderConfig(backend="cpu"))
    held = sorted(p.stem for p in ws.renders_dir.glob("*.png"))
    assert held == [f"{i:06d}" for i in range(0, 26, 5)]
    rdir = ws.renders_radiometric_dir
    before = {s: (read_image(ws.renders_dir / f"{s}.png"), read_image(rdir / f"{s}.png"),
                  np.load(rdir / f"{s}_kelvin.npy")) for s in held}
    assert all(b[1].dtype == np.uint16 and b[0].dtype == np.uint8 for b in before.values())
    assert all((rdir / "preview" / f"{s}.png").exists() for s in held)
    figs = ev.run(ws, ev.EvalConfig(lpips=False)).figures
    for key in ("psnr", "psnr_ply", "psnr_ply_no_flat_field", "psnr_ply_flat_field", "radiometric_mae_counts",
                "temperature_mae_k", "temperature_rmse_k"):
        assert np.isfinite(figs[key]), key
    assert figs["temperature_mae_k"] == pytest.approx(figs["radiometric_mae_counts"] / 18.0, rel=0.1, abs=0.02)
    assert figs["psnr_ply"] > 15.0
    saved = tmp_path / "map_copy"
    shutil.copytree(ws.map_dir, saved)
    # perturb every held-out frame's raw pixels
    rng = np.random.default_rng(5)
    for i in range(0, 26, 5):
        r = read_image(ws.raw_frame(i)).astype(np.int64)
        write_png(ws.raw_frame(i), np.clip(r + rng.integers(-400, 400, r.shape), 0, 65535).astype(np.uint16))
    stage.run(ws, cfg, force=True)
    assert len(seen) == 2 and seen[0].shape == seen[1].shape
    np.testing.assert_array_equal(seen[0], seen[1])          # the map saw exactly the same data
    assert read_radiometry(ws.radiometry_json) == (target, doc)
    shutil.rmtree(ws.map_dir)
    shutil.copytree(saved, ws.map_dir)                        # the same map, whatever the threads did
    render_run(ws, RenderConfig(backend="cpu"), force=True)
    for s in held:
        np.testing.assert_array_equal(read_image(ws.renders_dir / f"{s}.png"), before[s][0])
        np.testing.assert_array_equal(read_image(rdir / f"{s}.png"), before[s][1])
        np.testing.assert_array_equal(np.load(rdir / f"{s}_kelvin.npy"), before[s][2])
    after = ev.run(ws, ev.EvalConfig(lpips=False), force=True).figures
    assert after["radiometric_mae_counts"] > figs["radiometric_mae_counts"] + 50   # the references did change


def test_mesh_of_a_radiometric_map_carries_counts_and_kelvin(tmp_path):
    """`tomgs mesh` on a calibrated radiometric map: per-vertex counts inside the raw range and
    kelvin from the stored calibration, read back by plyfile; colours from the colormap."""
    from plyfile import PlyData
    from tests.test_map_mapper import _stage_cfg
    import tomgs_recon.stages.map as stage
    from tomgs_recon.stages.mesh import MeshConfig, run as mesh_run

    ws, s = _radiometric_workspace(tmp_path / "ws")
    cfg = _stage_cfg()
    cfg.target = "radiometric"
    cfg.kelvin_per_count = 1.0 / 18.0
    cfg.kelvin_offset = 293.15 - 7000.0 / 18.0
    stage.run(ws, cfg)
    res = mesh_run(ws, MeshConfig(backend="cpu", colormap="inferno", min_alpha=0.5))
    assert res.figures["vertex_properties"] == ["counts", "kelvin"]
    assert res.figures["vertices_seen_fraction"] > 0.5
    v = PlyData.read(str(ws.mesh_ply))["vertex"]
    counts, kelvin = np.asarray(v["counts"]), np.asarray(v["kelvin"])
    lo, hi = np.percentile(np.asarray(s.raw, np.float64), [0.1, 99.9])
    assert np.isfinite(counts).all() and lo - 200 < np.median(counts) < hi + 200
    np.testing.assert_allclose(kelvin, counts / 18.0 + 293.15 - 7000.0 / 18.0, rtol=1e-5)
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
    assert (rgb[:, 0] != rgb[:, 2]).any()    # inferno, not gray


def test_radiometric_config_weakens_the_default_identity_prior_only():
    """A radiometric map lets the per-frame terms follow the sensor drift (prior weight 0.01), but
    a weight the user set is kept."""
    from tomgs_recon.mapping.mapper import MapConfig
    from tomgs_recon.stages.map import radiometric_mapper_config

    mc = radiometric_mapper_config(MapConfig())
    assert mc.appearance.weight == pytest.approx(0.01) and mc.appearance.model == "global"
    set_by_user = MapConfig()
    set_by_user.appearance.weight = 0.5
    assert radiometric_mapper_config(set_by_user).appearance.weight == 0.5
    assert MapConfig().appearance.weight == 1.0   # the 8-bit default is untouched
