"""Per-keyframe appearance fields: the functional core, the file format, and the mapper learning a
per-frame tone change that a static map cannot (held-out frames get it interpolated in time)."""
import numpy as np
import pytest
import torch

from tomgs_formats.appearance import AppearanceGrids, read_appearance, write_appearance
from tomgs_recon.errors import InputError
from tomgs_recon.mapping.appearance import (AppearanceConfig, appearance_at, appearance_fields, apply_appearance,
                                            apply_sensor_field, drift_segments, grid_shape, interpolate_grids,
                                            remove_sensor_field, terms_in_time)


def test_grid_shape_and_identity():
    assert grid_shape(256, 320, 32) == (8, 10)
    assert grid_shape(48, 64, 32) == (2, 2)
    g = torch.rand(3, 5)
    assert torch.equal(apply_appearance(g, torch.zeros(2, 2, 2)), g)


def test_fields_are_bilinear_and_resolution_independent():
    grid = torch.zeros(2, 2, 2)
    grid[1, :, 1] = 0.2                  # bias: 0 on the left cell column, 0.2 on the right
    _, b = appearance_fields(grid, 4, 8)
    # half-pixel centres: the left quarter holds the left cell's value, then a linear ramp
    np.testing.assert_allclose(b[0].numpy(), [0, 0, 0.025, 0.075, 0.125, 0.175, 0.2, 0.2], atol=1e-6)
    _, b2 = appearance_fields(grid, 2, 4)   # a coarse render sees the same field, area-sampled
    assert abs(float(b2.mean()) - float(b.mean())) < 1e-6
    gain = torch.zeros(2, 1, 1)
    gain[0] = 0.5
    np.testing.assert_allclose(apply_appearance(torch.full((2, 2), 0.4), gain).numpy(), 0.6, atol=1e-6)


def test_interpolate_grids_linear_in_time_and_clamped():
    grids = np.stack([np.full((2, 1, 1), v, np.float32) for v in (0.0, 1.0, 3.0)])
    frames = np.array([10, 20, 40])
    assert interpolate_grids(grids, frames, 15)[0, 0, 0] == pytest.approx(0.5)
    assert interpolate_grids(grids, frames, 30)[1, 0, 0] == pytest.approx(2.0)
    assert interpolate_grids(grids, frames, 20)[0, 0, 0] == pytest.approx(1.0)
    assert interpolate_grids(grids, frames, 0)[0, 0, 0] == 0.0
    assert interpolate_grids(grids, frames, 99)[0, 0, 0] == 3.0
    # keyframes need not be sorted
    assert interpolate_grids(grids[::-1], frames[::-1], 15)[0, 0, 0] == pytest.approx(0.5)


def test_terms_in_time_follow_the_drift_line_past_one_outlier_keyframe():
    """A linear drift of the offsets (the sensor's) with one keyframe 6 counts off: the held-out
    frames next to it get the line, not the outlier; exact on a line, extrapolated at the ends, and
    a flat-field segment boundary keeps the other segment's keyframes out."""
    frames = np.arange(0, 100, 8)
    off = 0.4 * frames.astype(np.float64)           # counts: 12 counts/s at 30 frames/s
    noisy = off.copy()
    noisy[6] += 6.0                                  # keyframe 48 traded its offset with new content
    terms = np.stack([np.zeros_like(noisy), noisy], 1)[:, :, None, None]     # [K, 2, 1, 1]
    for t in (46, 50):
        lin = float(interpolate_grids(terms, frames, t)[1, 0, 0])
        fit = float(terms_in_time(terms, frames, t, 6)[1, 0, 0])
        assert abs(fit - 0.4 * t) < 0.5 * abs(lin - 0.4 * t) and abs(lin - 0.4 * t) > 2.5
    np.testing.assert_allclose(terms_in_time(off, frames, 37.0, 6), 0.4 * 37.0, atol=1e-9)
    last = off.copy()
    last[-1] += 6.0                                  # the outlier is the last keyframe (one-sided fit)
    assert terms_in_time(last, frames, 94.0, 6) == pytest.approx(0.4 * 94.0, abs=0.2)
    assert abs(float(interpolate_grids(last, frames, 94.0)) - 0.4 * 94.0) > 2.0
    assert terms_in_time(off, frames, 110.0, 6) == pytest.approx(44.0)   # past the last keyframe
    assert terms_in_time(off, frames, 110.0, 0) == pytest.approx(off[-1])  # 0: as interpolate_grids
    # an FFC at frame 50 resets the drift: frames after it see only their own segment's line
    reset = np.where(frames >= 50, 0.4 * (frames - 50), off)
    assert terms_in_time(reset, frames, 70.0, 6, breaks=[50]) == pytest.approx(8.0)
    assert list(drift_segments([False, True, True, False, False, True, False])) == [3, 6]
    g = torch.full((4, 5), 0.5)
    field = np.zeros((3, 1, 1), np.float32)
    field[2] = 1.0
    out = appearance_at(g, 37.0, frames, None, field, off / 100.0, nearest=6)
    np.testing.assert_allclose(out.numpy(), 0.5 + 0.4 * 37.0 / 100.0, atol=1e-6)


def test_removing_the_sensor_field_inverts_it():
    """The sequence-wide flat field (amplitude 0) and the full field with a frame's drift amplitude
    are undone exactly by :func:`remove_sensor_field`."""
    rng = np.random.default_rng(0)
    field = (0.05 * rng.normal(size=(3, 4, 5))).astype(np.float32)
    v = torch.as_tensor(rng.uniform(0.2, 0.8, (32, 40)).astype(np.float32))
    for amp in (0.0, 0.7):
        seen = apply_sensor_field(v.double(), torch.as_tensor(field), amp).numpy()
        np.testing.assert_allclose(remove_sensor_field(seen, field, amp), v.numpy(), atol=1e-6)
    assert np.abs(remove_sensor_field(apply_sensor_field(v.double(), torch.as_tensor(field), 0.7).numpy(), field)
                  - v.numpy()).max() > 0.01      # the drift shape is not part of the static field


def test_appearance_file_roundtrip_and_bad_file(tmp_path):
    g = np.random.default_rng(0).normal(size=(3, 2, 8, 10)).astype(np.float32)
    write_appearance(tmp_path / "a.npz", AppearanceGrids(g, np.array([1, 6, 11]), 32, 320, 256))
    back = read_appearance(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.grids, g)
    assert back.frames.tolist() == [1, 6, 11] and (back.cell_px, back.width, back.height) == (32, 320, 256)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.npz"):
        read_appearance(bad)
    np.savez(tmp_path / "short.npz", grids=g, frames=np.array([1, 2]), cell_px=32, image_size=np.array([320, 256]))
    with pytest.raises(InputError, match="short.npz"):
        read_appearance(tmp_path / "short.npz")


def _tone(n, h, w):
    """Per-frame bias ramp across the image whose sign and strength change linearly in time (the
    kind of smooth tone change a local AGC makes as the view moves), up to +-0.25."""
    x = (np.arange(w) + 0.5) / w * 2 - 1
    return [0.25 * (2 * t / (n - 1) - 1) * np.broadcast_to(x, (h, w)) for t in range(n)]


def test_mapper_learns_per_frame_tone_and_held_out_views_get_it():
    from tests.test_map_mapper import _backend, _psnr, _sequence
    from tomgs_recon.mapping.mapper import MapConfig, train_map
    from tomgs_recon.mapping.raster import rasterize

    torch.manual_seed(0)
    img, depth, T_cw, cam, _ = _sequence(n=16, w=64, h=48)
    n, h, w = img.shape
    toned = np.clip(img + np.stack(_tone(n, h, w)), 0, 1).astype(np.float32)
    kf = [i for i in range(n) if i % 5 != 0][::2]
    held = [i for i in range(n) if i % 5 == 0 and i not in kf]
    res = {}
    for on in (False, True):
        cfg = MapConfig(backend=_backend(), init_iterations=40, iters_per_keyframe=6, final_iterations=60,
                        views_per_iter=2, random_past=1, densify_every=30, densify_from=20,
                        spawn_downsample_first=4, spawn_downsample=8, coarse_factor=1,
                        appearance=AppearanceConfig(enabled=on, model="grid", cell_px=16, lr=5e-3))
        model, log = train_map(toned[kf], T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg,
                               progress=False)
        ps = []
        for i in held:
            with torch.no_grad():
                out = rasterize(model.means, model.quats, model.scales, model.opacities, model.gray,
                                T_cw[i], cam.K, w, h, backend=_backend())
                g = out.gray
                if on:
                    used = log["keyframes_used"]
                    grid = interpolate_grids(log["appearance"][used], [kf[j] for j in used], i)
                    g = apply_appearance(g, torch.as_tensor(grid))
            ps.append(_psnr(g.numpy(), toned[i]))
        res[on] = (float(np.mean(ps)), log)
    assert res[False][1]["appearance"] is None
    assert res[True][0] > res[False][0] + 2.0, (res[True][0], res[False][0])
    # the learned bias grids follow the applied ramp: right-minus-left bias grows with time
    app, used = res[True][1]["appearance"], res[True][1]["keyframes_used"]
    slope = [float(app[j, 1, :, -1].mean() - app[j, 1, :, 0].mean()) for j in used]
    t = [kf[j] for j in used]
    assert np.corrcoef(t, slope)[0, 1] > 0.8, (t, slope)
