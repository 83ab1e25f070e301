"""Mapper: a short run on a tiny simulated sequence (GT poses + GT depth as if tracked) lowers the
loss and reaches a held-out PSNR bound; `tomgs map` stage writes every artifact, the PLY has the
exact standard header and loads with plyfile, reruns skip, a killed run resumes from the checkpoint."""
import copy
import json

import numpy as np
import pytest
import torch
from plyfile import PlyData

from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.mapping.appearance import AppearanceConfig
from tomgs_recon.mapping.keyframes import is_new_keyframe, update_window
from tomgs_recon.mapping.mapper import MapConfig, train_map
from tomgs_recon.mapping.raster import rasterize


def _backend():
    try:
        from tomgs_recon.mapping import raster_cpu  # noqa: F401
        return "cpu"
    except ImportError:
        return "torch"


def _sequence(n=16, w=80, h=64):
    from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence
    from tomgs_recon.simulate.sensor import SensorConfig
    # a 116 mK sensor, the one these bounds are set for: at the default 50 mK the first
    # losses start lower and the full-size ratio is 0.66, not below 0.6
    s = simulate_sequence(SimConfig(frames=n, width=w, height=h, seed=0,
                                    sensor=SensorConfig(temporal_sigma=2.0, row_noise_sigma=0.6)))
    raw = s.raw.astype(np.float64)
    lo, hi = np.percentile(raw, 1), np.percentile(raw, 99)         # one global linear stretch
    img = np.clip((raw - lo) / (hi - lo), 0, 1).astype(np.float32)
    return img, s.depth.astype(np.float32), invert_pose(s.T_wc), s.camera, s


def _psnr(a, b):
    return float(-10 * np.log10(np.mean((np.clip(a, 0, 1) - b) ** 2)))


@pytest.fixture(scope="module", params=[1, 2], ids=["full-size", "coarse-to-fine"])
def short_run(request):
    torch.manual_seed(0)
    img, depth, T_cw, cam, _ = _sequence(n=16, w=64, h=48)
    kf = [i for i in range(len(img)) if i % 5 != 0][::2]            # 7 keyframes, none held out
    cfg = MapConfig(backend=_backend(), init_iterations=40, iters_per_keyframe=6, final_iterations=50,
                    final_per_view=0.0, views_per_iter=2, random_past=1, densify_every=30, densify_from=20,
                    spawn_downsample_first=4, spawn_downsample=8, coarse_factor=request.param,
                    # one global stretch, no per-frame tone: the appearance fields would only add
                    # parameters here (they are tested in test_map_appearance.py)
                    appearance=AppearanceConfig(enabled=False))
    model, log = train_map(img[kf], T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg, progress=False)
    return img, T_cw, cam, kf, model, log, request.param


def test_short_run_lowers_loss_and_reaches_psnr(short_run):
    img, T_cw, cam, kf, model, log, coarse = short_run
    loss = np.asarray(log["loss"])
    if coarse == 1:   # one run's last window moves by ~15 % with float rounding alone (0.56-0.67 of the first)
        assert loss[-20:].mean() < 0.7 * loss[:10].mean()
    else:   # keyframe losses are at half size (smoother images): compare within each phase
        ph = np.asarray(log["phase"])
        first = loss[ph == "map"]
        assert first[-5:].mean() < 0.8 * first[:5].mean() or first.min() < 0.6 * first[0]
        fin = loss[ph == "final"]
        assert fin[-10:].mean() < fin[:10].mean()
    assert len(model) > 100 and np.isfinite(model.means.numpy()).all()
    held = [i for i in range(len(img)) if i % 5 == 0 and i not in kf]
    ps = []
    for i in held:
        with torch.no_grad():
            out = rasterize(model.means, model.quats, model.scales, model.opacities, model.gray,
                            T_cw[i], cam.K, cam.width, cam.height, backend=_backend())
        ps.append(_psnr(out.gray.numpy(), img[i]))
    assert np.mean(ps) >= 21.0, ps
    assert set(log["keyframes_used"]) | set(log["keyframes_dropped"]) == set(range(len(kf)))
    assert log["keyframes_used"][0] == 0
    assert log["render_ms"] > 0 and log["renders"] > 0
    assert any("densify" in e for e in log["events"])


def test_coarse_training_data_and_camera():
    """coarse_factor=2: half-size images (area average), proxy depth and camera with the pixel-centre
    convention (a point projecting to full-size pixel (u, v) lands on ((u + 0.5) / 2 - 0.5, ...))."""
    from tomgs_recon.mapping.mapper import Mapper
    img, depth, T_cw, cam, _ = _sequence(n=3, w=64, h=48)
    m = Mapper(img, T_cw, depth, np.ones_like(depth, bool), cam, MapConfig(backend=_backend(), coarse_factor=2))
    co = m.views.coarse(1)
    assert co.img.shape == (24, 32) and co.proxy.shape == (24, 32) and co.valid.shape == (24, 32)
    np.testing.assert_allclose(co.img[3, 5].item(), img[1, 6:8, 10:12].mean(), atol=1e-6)
    c2 = m.views.coarse_cam
    X = np.array([0.3, -0.2, 2.0])
    u, v = cam.fx * X[0] / X[2] + cam.cx, cam.fy * X[1] / X[2] + cam.cy
    u2, v2 = c2.fx * X[0] / X[2] + c2.cx, c2.fy * X[1] / X[2] + c2.cy
    np.testing.assert_allclose([u2, v2], [(u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5], atol=1e-9)
    assert Mapper(img, T_cw, depth, np.ones_like(depth, bool), cam, MapConfig(coarse_factor=1)).views.coarse_cam is None


def test_keyframe_test_and_window_rules():
    cfg = MapConfig()
    assert is_new_keyframe(0.05, 1.0, 0.99, cfg)            # far (> 0.04 x median depth)
    assert not is_new_keyframe(0.03, 1.0, 0.99, cfg)        # near and overlapping
    assert is_new_keyframe(0.03, 1.0, 0.5, cfg)             # little overlap and moved > 0.02
    assert not is_new_keyframe(0.01, 1.0, 0.5, cfg)         # barely moved
    n = 20
    vis = {k: torch.zeros(n, dtype=torch.bool) for k in range(4)}
    vis[0][:10] = True; vis[1][:10] = True; vis[2][:10] = True; vis[3][5:15] = True
    vis[0][:] = False; vis[0][15:] = True                     # kf 0 shares nothing with the new kf 3
    centres = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    win, removed = update_window([2, 1, 0], 3, vis, centres, cfg)
    assert win == [3, 2, 1] and removed == [0]               # overlap coefficient 0 <= 0.3 cutoff
    cfg.window_size = 2
    vis[0][:] = True
    win, removed = update_window([2, 1, 0], 3, vis, centres, cfg)
    # one removal per insertion (MonoGS): DSO score sqrt(d(i,new))·Σ1/d(i,j) is largest for kf 0
    assert win == [3, 2, 1] and removed == [0]


# ----------------------------------------------------------------------------------------------
def _make_workspace(root):
    from tomgs_formats.depthmaps import write_depth
    from tomgs_formats.frames import FrameRecord, write_camera, write_frames
    from tomgs_formats.images import write_png
    from tomgs_formats.trajectory import write_tum
    from tomgs_formats.workspace import Workspace, frame_stem

    img, depth, T_cw, cam, s = _sequence(n=10, w=64, h=48)
    ws = Workspace(root)
    frames = [FrameRecord(i, f"{frame_stem(i)}.png", float(s.timestamps[i])) for i in range(len(img))]
    write_frames(ws, frames)
    write_camera(ws, cam)
    for i in range(len(img)):
        write_png(ws.enhanced_frame(i), (img[i] * 255).round().astype(np.uint8))
    kfs = [1, 3, 4, 7, 9]
    write_tum(ws.trajectory_txt, s.timestamps, s.T_wc)
    ws.keyframes_json.write_text(json.dumps({"keyframes": [{"index": k, "name": frames[k].name} for k in kfs]}))
    rng = np.random.default_rng(0)
    for k in kfs:
        valid = rng.uniform(size=depth[k].shape) > 0.3
        write_depth(ws.tracking_depth_dir / f"{frame_stem(k)}.npy", np.where(valid, depth[k], 0), preview=False)
        write_png(ws.tracking_depth_dir / f"{frame_stem(k)}_valid.png", (valid * 255).astype(np.uint8))
        write_depth(ws.prior_frame(k), s.prior_disp[k], preview=False)
    ws.priors_meta_json.write_text(json.dumps({"model": "sim", "kind": "disparity", "metric": False}))
    return ws, kfs


def _stage_cfg():
    from tomgs_recon.stages.map import MapStageConfig
    mc = MapConfig(backend=_backend(), init_iterations=12, iters_per_keyframe=4, final_iterations=12,
                   densify_every=10, densify_from=5, checkpoint_every_keyframes=1, checkpoint_every_iters=4)
    return MapStageConfig(progress=False, mapper=mc)


def test_map_stage_artifacts_ply_and_resume(tmp_path, monkeypatch):
    from tomgs_formats.splat_ply import splat_property_names
    import tomgs_recon.stages.map as stage

    ws, kfs = _make_workspace(tmp_path / "ws")

    # 1) a run killed after its second checkpoint
    real = stage.train_map
    calls = {"n": 0}

    class Killed(Exception):
        pass

    def killing(*a, checkpoint_cb=None, **kw):
        def cb(st):
            checkpoint_cb(st)
            calls["n"] += 1
            if calls["n"] == 2:
                raise Killed()
        return real(*a, checkpoint_cb=cb, **kw)

    monkeypatch.setattr(stage, "train_map", killing)
    with pytest.raises(Killed):
        stage.run(ws, _stage_cfg())
    assert ws.map_checkpoint.exists() and not ws.splats_ply.exists()
    monkeypatch.setattr(stage, "train_map", real)

    # 2) the rerun resumes and completes
    res = stage.run(ws, _stage_cfg())
    assert not res.skipped and res.figures["resumed"] is True
    log = json.loads((ws.map_dir / "train_log.json").read_text())
    assert log["resumed"] and len(log["iter"]) == log["iter"][-1] + 1   # no iteration lost or repeated
    for p in (ws.splats_ply, ws.map_dir / "loss_curve.png", ws.map_dir / "frames.json", ws.map_checkpoint):
        assert p.exists(), p
    used = json.loads((ws.map_dir / "frames.json").read_text())["frames"]
    assert set(used) <= set(kfs) and used[0] == kfs[0]
    for k in kfs:
        assert (ws.proxy_depth_dir / f"{k:06d}.npy").exists() and (ws.proxy_depth_dir / f"{k:06d}.png").exists()
    meta = json.loads((ws.proxy_depth_dir / "meta.json").read_text())
    assert meta["prior_kind"] == "disparity" and all(f["used_prior"] for f in meta["keyframes"])
    pd = np.load(ws.proxy_depth_dir / f"{kfs[0]:06d}.npy")
    assert (pd > 0).mean() > 0.95                                 # holes filled from the aligned prior

    # 3) exact PLY header and plyfile load
    raw = ws.splats_ply.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    n = res.figures["gaussians"]
    names = splat_property_names("dc")   # SH degree 0: the map has no view-dependent terms; 8-bit map: no extras
    expect = ("ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
              + "".join(f"property float {k}\n" for k in names) + "end_header\n").encode()
    assert raw[:end] == expect and len(raw) - end == n * 4 * len(names)
    v = PlyData.read(str(ws.splats_ply))["vertex"]
    assert v.count == n and [p.name for p in v.properties] == names
    g = 0.5 + 0.28209479177387814 * np.asarray(v["f_dc_0"])
    assert g.min() >= -1e-5 and g.max() <= 1 + 1e-5

    # 4) unchanged rerun is skipped
    assert stage.run(ws, _stage_cfg()).skipped


def test_refinement_starts_coarse_then_renders_full_size(monkeypatch):
    """final_coarse_per_view x N refinement iterations render at 1/coarse_factor, then
    final_iterations at full size."""
    from tomgs_recon.mapping import mapper as mapper_mod
    img, depth, T_cw, cam, _ = _sequence(n=6, w=64, h=48)
    seen = []
    orig = mapper_mod.Mapper.render

    def spy(self, k, grad=True, cam=None):
        seen.append((self.phase, self.final_iter, (cam or self.cam).width))
        return orig(self, k, grad=grad, cam=cam)

    monkeypatch.setattr(mapper_mod.Mapper, "render", spy)
    cfg = MapConfig(backend=_backend(), init_iterations=4, iters_per_keyframe=2, final_iterations=4,
                    final_coarse_per_view=2, coarse_factor=2, spawn_downsample_first=4, spawn_downsample=8,
                    budget_kept_views=False)   # the budget of every input, whichever the keyframe test keeps
    _, log = train_map(img[:3], T_cw[:3], depth[:3], np.ones_like(depth[:3], bool), cam, cfg, progress=False)
    final = [(it, w) for ph, it, w in seen if ph == "final"]
    assert [w for it, w in final if it < 6] == [32] * 6          # 2 per keyframe x 3 keyframes
    assert [w for it, w in final if it >= 6] == [64] * 4
    assert list(log["phase"]).count("final") == 10


def test_support_frames_fill_long_gaps():
    from tomgs_recon.mapping.keyframes import support_frames
    assert support_frames([0, 10], 11, 0) == []
    assert support_frames([0, 10], 11, 4) == [3, 7]                  # gaps 3, 4, 3
    assert support_frames([0, 10], 20, 4) == [3, 7, 13, 16, 19]      # and up to the last frame
    assert support_frames([0, 10], 11, 4, exclude=[3]) == [7]        # lost / frozen frames skipped
    assert support_frames([0, 2, 4], 5, 3) == []
    kfs = [0, 4, 8, 24, 63, 112, 160, 239]
    views = sorted(kfs + support_frames(kfs, 240, 6))
    assert max(np.diff(views)) <= 6 and views[-1] == 239


def test_map_stage_support_views(tmp_path, monkeypatch):
    """--support-gap: frames between tracker keyframes become photometric-only views: kept (no
    keyframe test), never spawn Gaussians, listed in frames.json so they are not held out, and
    carry their own appearance grids."""
    from tomgs_formats.appearance import read_appearance
    from tomgs_recon.stages.common import heldout_indices
    import tomgs_recon.stages.map as stage

    ws, kfs = _make_workspace(tmp_path / "ws")            # keyframes 1 3 4 7 9 of 10 frames
    cfg = _stage_cfg()
    cfg.support_gap = 1
    cfg.holdout_every = 0  # support views only here (the held-out rule: tests/test_track_sfm.py)
    seen = {}
    real = stage.train_map

    def spy(*a, **kw):
        model, log = real(*a, **kw)
        seen["kf_id"], seen["support"] = model.kf_id.numpy().copy(), kw["support"]
        return model, log

    monkeypatch.setattr(stage, "train_map", spy)
    res = stage.run(ws, cfg)
    doc = json.loads((ws.map_dir / "frames.json").read_text())
    assert doc["support"] == [2, 5, 6, 8]                           # frame 0 precedes the first keyframe
    assert set(doc["support"]) <= set(doc["frames"]) and res.figures["support_views"] == 4
    views = sorted(kfs + doc["support"])
    sup_pos = {i for i, k in enumerate(views) if k in doc["support"]}
    assert list(seen["support"]) == [i in sup_pos for i in range(len(views))]
    assert not set(np.unique(seen["kf_id"])) & sup_pos               # no Gaussian spawned from a support view
    held = heldout_indices(ws)
    assert 5 not in held and 0 in held
    app = read_appearance(ws.appearance_npz)
    assert set(doc["support"]) <= set(app.frames.tolist())
    assert all(not (ws.proxy_depth_dir / f"{k:06d}.npy").exists() for k in doc["support"])


def test_checkpoint_without_strategy_extent_resumes():
    """A checkpoint whose strategy state lacks ``scene_scale`` (written before the strategy kept
    the extent in its state) resumes with the mapper's extent and densifies on."""
    from tomgs_recon.mapping.mapper import Mapper
    img, depth, T_cw, cam, _ = _sequence(n=6, w=32, h=24)
    kf = [0, 2, 4]
    cfg = MapConfig(backend=_backend(), init_iterations=4, iters_per_keyframe=2, final_iterations=4,
                    final_coarse_per_view=2.0,
                    views_per_iter=2, random_past=0, densify_every=2, densify_from=1, final_densify_fraction=0.5,
                    spawn_downsample_first=12, spawn_downsample=24, checkpoint_every_keyframes=1,
                    appearance=AppearanceConfig(enabled=False))
    args = (img[kf], T_cw[kf], depth[kf], np.ones_like(depth[kf], bool), cam, cfg)
    cks = []
    # deep copy: the state dict shares Adam's per-parameter state, which the run goes on editing
    train_map(*args, progress=False, checkpoint_cb=lambda d: cks.append(copy.deepcopy(d)) if not cks else None)
    mid = cks[0]
    assert mid["strategy"]["scene_scale"] > 0 and mid["phase"] == "map"
    old = dict(mid, strategy={k: v for k, v in mid["strategy"].items() if k != "scene_scale"})
    m = Mapper(*args)
    m.load_state_dict(old)
    assert m.strategy_state["scene_scale"] == m.extent == mid["strategy"]["scene_scale"]
    n_events = sum("densify" in e for e in m.log["events"])
    m.run()
    assert m.phase == "done" and len(m.model) > 0
    assert sum("densify" in e for e in m.log["events"]) > n_events
