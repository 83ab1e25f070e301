"""Submaps (`tomgs map --submaps`): the split covers every keyframe with the configured overlap,
ownership keeps each Gaussian exactly once, the merged map is one PLY that independent readers and
`tomgs render` take, and a rerun reuses finished submaps and resumes an interrupted one."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from plyfile import PlyData
from typer.testing import CliRunner

from tests._ray_local import ray_local  # noqa: F401  (fixture)

from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.mapping.submaps import (SubmapConfig, keyframe_owner, merge_arrays, point_owner,
                                         sample_points, split_keyframes, submap_count)


def _look_z(centres: np.ndarray, yaw: np.ndarray | None = None) -> np.ndarray:
    """T_cw [K,4,4] of cameras at ``centres`` looking along +z (rotated by ``yaw`` about y)."""
    out = np.tile(np.eye(4), (len(centres), 1, 1))
    for i, c in enumerate(centres):
        a = 0.0 if yaw is None else yaw[i]
        R_wc = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        out[i, :3, :3] = R_wc.T
        out[i, :3, 3] = -R_wc.T @ c
    return out


CAM = PinholeCamera(fx=60.0, fy=60.0, cx=40.0, cy=32.0, width=80, height=64)


def _points(T_cw, depth=2.0):
    d = np.full((CAM.height, CAM.width), depth, np.float32)
    return [sample_points(d, np.ones(d.shape, bool), T, CAM.K, 16) for T in T_cw]


def test_split_covers_every_keyframe_with_the_configured_overlap():
    T = _look_z(np.stack([np.arange(30) * 0.5, np.zeros(30), np.zeros(30)], 1))   # sideways along x
    med = np.full(30, 2.0)
    for n, overlap in ((3, 2), (4, 0), (2, 5)):
        subs = split_keyframes(T, med, n, overlap)
        assert len(subs) == n
        owned = np.concatenate([s.owned for s in subs])
        assert sorted(owned.tolist()) == list(range(30))                      # each keyframe owned once
        for s in subs:
            assert np.all(np.diff(s.owned) == 1)                                 # a contiguous run
            lo, hi = max(s.owned[0] - overlap, 0), min(s.owned[-1] + overlap, 29)
            assert s.views.tolist() == list(range(lo, hi + 1))                   # owned + margin, nothing else
        sizes = [len(s.owned) for s in subs]
        assert max(sizes) - min(sizes) <= 1                                      # even motion: even runs
    assert keyframe_owner(subs, 30).tolist() == [s.index for s in subs for _ in s.owned]


def test_split_follows_path_length_and_a_pan_on_the_spot():
    # half the keyframes crawl, half move 10x faster: runs are shorter where the camera moves fast
    x = np.concatenate([np.arange(20) * 0.05, 1.0 + np.arange(20) * 0.5])
    T = _look_z(np.stack([x, np.zeros(40), np.zeros(40)], 1))
    subs = split_keyframes(T, np.full(40, 2.0), 2, 0)
    assert len(subs[0].owned) > 20 > len(subs[1].owned)
    # a pure pan: no camera motion, the anchors (looked-at points) still move
    T = _look_z(np.zeros((24, 3)), yaw=np.linspace(0, 2.0, 24))
    subs = split_keyframes(T, np.full(24, 2.0), 3, 1)
    assert [len(s.owned) for s in subs] == [8, 8, 8]


def test_a_revisit_joins_the_margin_through_covisibility():
    # out along x and back: keyframe 39 - i stands where keyframe i stood
    x = np.concatenate([np.arange(20), np.arange(19, -1, -1)]) * 0.5
    T = _look_z(np.stack([x, np.zeros(40), np.zeros(40)], 1))
    med = np.full(40, 2.0)
    subs = split_keyframes(T, med, 4, 1, points=_points(T), K=CAM.K, size=(80, 64))
    first = subs[0]
    assert first.owned.tolist() == list(range(10))
    back = set(first.views.tolist()) - set(range(11))
    assert not back & set(range(14, 26))                # nothing from the far end of the walk
    assert set(range(30, 40)) <= back                   # the return leg over the same stretch
    plain = split_keyframes(T, med, 4, 1)
    assert plain[0].views.tolist() == list(range(11))   # without depth samples: the margin only


def test_ownership_keeps_every_gaussian_exactly_once_and_merge_counts():
    rng = np.random.default_rng(0)
    T = _look_z(np.stack([np.arange(20) * 0.5, np.zeros(20), np.zeros(20)], 1))
    med = np.full(20, 2.0)
    subs = split_keyframes(T, med, 3, 2)
    kf_owner = keyframe_owner(subs, 20)
    # every submap mapped the whole overlap: the same surface points from each, plus some unseen ones
    pts = np.concatenate([np.stack([rng.uniform(-1, 10.5, 500), rng.uniform(-0.5, 0.5, 500),
                                    rng.uniform(1.5, 2.5, 500)], 1),
                          rng.normal(0, 20, (50, 3))])
    own = point_owner(pts, T, med, CAM.K, (80, 64), kf_owner)
    assert own.shape == (550,) and set(own.tolist()) <= {0, 1, 2} and len(set(own.tolist())) == 3
    parts = [{"means": pts, "gray": np.full(550, float(s.index))} for s in subs]
    merged = merge_arrays(parts, [own == s.index for s in subs])
    assert len(merged["means"]) == 550                                   # each point kept once, not 3x
    assert sorted(map(tuple, merged["means"])) == sorted(map(tuple, pts))
    assert np.array_equal(np.sort(merged["gray"]), np.sort(own.astype(float)))  # from its owner
    # a point right in front of keyframe 0 belongs to the first submap, one before keyframe 19 to the last
    ends = point_owner(np.array([[0.0, 0, 1.0], [9.5, 0, 1.0]]), T, med, CAM.K, (80, 64), kf_owner)
    assert ends.tolist() == [0, 2]
    two = merge_arrays([{"a": np.arange(5)}, {"a": np.arange(7)}],
                       [np.array([1, 0, 1, 0, 1], bool), np.ones(7, bool)])
    assert two["a"].tolist() == [0, 2, 4] + list(range(7))
    with pytest.raises(ValueError):
        merge_arrays([{"a": np.arange(5)}], [np.ones(4, bool)])


def test_submap_count_rule_and_config_check():
    cfg = SubmapConfig()
    assert submap_count("1", 500, cfg) == 1
    assert submap_count("auto", 60, cfg) == 1 and submap_count("auto", 61, cfg) == 2
    assert submap_count("auto", 250, cfg) == 5
    assert submap_count("4", 5, cfg) == 2                  # at least min_keyframes owned each
    SubmapConfig(count="auto").check()
    for bad in (SubmapConfig(count="0"), SubmapConfig(count="two"), SubmapConfig(overlap=-1),
                SubmapConfig(covis_min=0.0)):
        with pytest.raises(ValueError):
            bad.check()


# --- the stage -----------------------------------------------------------------------------------
def _workspace(root, n=30):
    """Enhanced frames, ground-truth poses and depth; keyframes every other frame (12 not held out)."""
    from tests.test_map_mapper import _sequence
    from tomgs_formats.depthmaps import write_depth
    from tomgs_formats.frames import FrameRecord, write_camera, write_frames
    from tomgs_formats.images import write_png
    from tomgs_formats.trajectory import write_tum
    from tomgs_formats.workspace import Workspace, frame_stem

    img, depth, _, cam, s = _sequence(n=n, w=64, h=48)
    ws = Workspace(root)
    frames = [FrameRecord(i, f"{frame_stem(i)}.png", float(s.timestamps[i])) for i in range(n)]
    write_frames(ws, frames)
    write_camera(ws, cam)
    for i in range(n):
        write_png(ws.enhanced_frame(i), (img[i] * 255).round().astype(np.uint8))
    kfs = list(range(1, n, 2))
    write_tum(ws.trajectory_txt, s.timestamps, s.T_wc)
    ws.keyframes_json.write_text(json.dumps({"keyframes": [{"index": k, "name": frames[k].name} for k in kfs]}))
    for k in kfs:
        write_depth(ws.tracking_depth(k), depth[k], preview=False)
    return ws


FAST = ["--backend", "cpu", "--init-iterations", "12", "--iterations", "4", "--final-iterations", "12",
        "--coarse", "1"]


def _cfg(count="2"):
    from tomgs_recon.stages.pipeline import make_config
    return make_config("map", **{"submaps.count": count, "progress": False, "mapper.backend": "cpu",
                                 "mapper.init_iterations": 12, "mapper.iters_per_keyframe": 4,
                                 "mapper.final_iterations": 12, "mapper.coarse_factor": 1,
                                 "mapper.checkpoint_every_keyframes": 1, "mapper.checkpoint_every_iters": 4})


def test_map_submaps_cli_writes_one_ply_that_render_takes(tmp_path):
    from tomgs_cli.app import app
    from tomgs_formats.appearance import read_appearance
    from tomgs_formats.manifest import Manifest
    from tomgs_formats.mapdocs import read_map_frames, read_train_log
    from tomgs_recon.stages.render import RenderConfig, run as render_run

    ws = _workspace(tmp_path / "ws")
    r = CliRunner().invoke(app, ["map", str(ws.root), "--submaps", "2", *FAST])
    assert r.exit_code == 0, r.output
    fig = Manifest(ws).stage("map")["figures"]
    assert fig["submaps"] == 2 and fig["submaps_reused"] == 0
    log = read_train_log(ws).mapper
    subs = log["submaps"]
    ply = PlyData.read(str(ws.splats_ply))                         # an independent parser
    n = ply["vertex"].count
    assert n == fig["gaussians"] == sum(s["gaussians_kept"] for s in subs)
    assert n < sum(s["gaussians"] for s in subs)                   # the overlap is not doubled
    assert all(0 < s["gaussians_kept"] < s["gaussians"] for s in subs)
    refit = log["submap_tone"]["refit"]                            # every mapping view's terms refitted
    assert refit["frames"] == len(read_map_frames(ws).frames) and refit["mse_after"] <= refit["mse_before"]
    assert all(ws.submap_result(i).exists() and not ws.submap_checkpoint(i).exists() for i in (0, 1))
    frames = read_map_frames(ws).frames
    assert not any(f % 5 == 0 for f in frames)                     # held-out frames never trained on
    app_ = read_appearance(ws.appearance_npz)
    assert app_.frames.tolist() == frames                          # one appearance row per mapping view
    res = render_run(ws, RenderConfig(backend="cpu"))
    assert res.figures["views"] == 6                               # frames 0, 5, ..., 25
    assert len(list(ws.renders_dir.glob("*.png"))) == 6
    # back to one map: the submap folders go, the parameters are a plain run's again
    r = CliRunner().invoke(app, ["map", str(ws.root), *FAST])
    assert r.exit_code == 0, r.output
    assert not ws.submaps_dir.exists()
    assert "submaps" not in Manifest(ws).stage("map")["params"]
    assert "submaps" not in read_train_log(ws).mapper


def test_bad_submaps_value_is_one_error_line(tmp_path):
    from tomgs_cli.app import app

    ws = _workspace(tmp_path / "ws", n=12)
    r = CliRunner().invoke(app, ["map", str(ws.root), "--submaps", "zero", *FAST])
    assert r.exit_code == 1 and "error: --submaps 'zero'" in r.output
    with pytest.raises(InputError):
        _cfg("-2").check()


def test_rerun_reuses_finished_submaps_and_resumes_an_interrupted_one(tmp_path, monkeypatch):
    import tomgs_recon.stages.map_submaps as ms
    from tomgs_recon.stages.map import run

    ws = _workspace(tmp_path / "ws")
    real = ms.train_map
    calls = []

    def interrupted(*a, **kw):
        """Submap 1 stops (as if killed) right after its second checkpoint."""
        saves = []
        calls.append(kw.get("resume_state") is not None)
        if len(calls) == 2:
            cb = kw["checkpoint_cb"]

            def cb2(st):
                cb(st)
                saves.append(1)
                if len(saves) == 2:
                    raise KeyboardInterrupt
            kw["checkpoint_cb"] = cb2
        return real(*a, **kw)

    monkeypatch.setattr(ms, "train_map", interrupted)
    tasks = []
    real_task = ms.map_submap

    def sent(task):   # each submap's task survives pickling (a parallel executor sends it elsewhere)
        tasks.append(task.index)
        return real_task(pickle.loads(pickle.dumps(task)))
    monkeypatch.setattr(ms, "map_submap", sent)
    with pytest.raises(KeyboardInterrupt):
        run(ws, _cfg())
    assert tasks == [0, 1]
    assert ws.submap_result(0).exists() and not ws.submap_result(1).exists()
    assert ws.submap_checkpoint(1).exists() and not ws.splats_ply.exists()
    res = run(ws, _cfg())
    assert calls == [False, False, True]         # submap 0 not mapped again; submap 1 resumed
    assert res.figures["submaps_reused"] == 1 and res.figures["resumed"] is True
    assert ws.splats_ply.exists() and not ws.submap_checkpoint(1).exists()
    assert run(ws, _cfg()).skipped               # up to date: nothing runs
    assert len(calls) == 3


def test_radiometric_submaps_share_one_normalisation_and_one_sensor_field(tmp_path):
    from tests.test_map_radiometry import _radiometric_workspace
    from tomgs_formats.appearance import read_appearance
    from tomgs_formats.splat_ply import read_splat_ply
    from tomgs_recon.stages.map import run
    from tomgs_recon.stages.render import RenderConfig, run as render_run

    ws, _ = _radiometric_workspace(tmp_path / "ws")
    cfg = _cfg()
    cfg.target = "radiometric"
    res = run(ws, cfg)
    assert res.figures["submaps"] == 2 and res.figures["target"] == "radiometric"
    ply = read_splat_ply(ws.splats_ply)
    assert len(ply["means"]) == res.figures["gaussians"] and "counts" in ply["extra"]
    app = read_appearance(ws.appearance_npz)
    assert app.field is not None and app.drift.shape == app.frames.shape
    assert ws.nuc_pattern_npy.exists()
    assert render_run(ws, RenderConfig(backend="cpu")).figures["views"] == 6


def test_submaps_map_as_parallel_ray_tasks_and_a_rerun_reuses_them(tmp_path, ray_local):
    """`--ray`: the submaps are mapped in Ray workers; their results are the same resumable units,
    so a plain rerun reuses both and the stage's fingerprint does not depend on how it ran."""
    from tomgs_formats.manifest import Manifest
    import tomgs_recon.stages.map as stage

    ws = _workspace(tmp_path / "ws")
    cfg = _cfg("2")
    cfg.ray = True
    res = stage.run(ws, cfg)
    assert res.figures["submaps"] == 2 and res.figures["submaps_reused"] == 0
    assert all(ws.submap_result(i).exists() for i in (0, 1))
    assert PlyData.read(str(ws.splats_ply))["vertex"].count == res.figures["gaussians"]
    params = Manifest(ws).stage("map")["params"]
    assert "ray" not in params and "ray_address" not in params
    ws.splats_ply.unlink()                      # the stage reruns; the submaps stay finished
    again = stage.run(ws, _cfg("2"))
    assert again.figures["submaps_reused"] == 2
    assert again.figures["gaussians"] == res.figures["gaussians"]


# --- tone: submaps brought into one tone before the merge ----------------------------------------
def _wall(tone_gain=1.0, tone_offset=0.0):
    """PLY arrays of a textured wall at z = 3 (x in [-3, 3]), its gray through an affine tone."""
    x, y = np.meshgrid(np.linspace(-3, 3, 90), np.linspace(-1.2, 1.2, 36))
    n = x.size
    # distinct depths: the blending order is the same whichever submap a Gaussian comes from
    z = 3.0 + 0.05 * np.random.default_rng(1).permutation(n) / n
    means = np.stack([x.ravel(), y.ravel(), z], 1).astype(np.float32)
    gray = 0.5 + 0.3 * np.sin(2.0 * x.ravel()) * np.cos(1.5 * y.ravel())
    return {"means": means, "quats_wxyz": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
            "log_scales": np.full((n, 3), np.log(0.06), np.float32),
            "opacity_logits": np.full(n, 4.0, np.float32),
            "gray": (tone_gain * gray + tone_offset).astype(np.float32)}


TONE_CAM = PinholeCamera(fx=40.0, fy=40.0, cx=23.5, cy=15.5, width=48, height=32)


def _tone_results(gain_b=0.8, offset_b=0.2):
    """Two submaps of the same wall: A in the frames' tone (identity terms), B in a tone ``gain_b``
    x gray + ``offset_b`` with per-frame terms that undo it, so each fits the frames on its own."""
    T = _look_z(np.stack([np.linspace(-1.5, 1.5, 4), np.zeros(4), np.zeros(4)], 1))
    kfs = [1, 2, 3, 4]
    inv = np.zeros((2, 1, 1), np.float32)
    inv[0], inv[1] = 1.0 / gain_b - 1.0, -offset_b / gain_b
    a = {"index": 0, "ply": _wall(), "frames_used": [1, 2, 3], "frames_dropped": [], "support_used": [],
         "appearance": np.zeros((3, 2, 1, 1), np.float32), "cell_px": 0, "sensor_field": None, "drift": None,
         "log": {"backend": "cpu"}}
    b = dict(a, index=1, ply=_wall(gain_b, offset_b), frames_used=[2, 3, 4],
             appearance=np.stack([inv] * 3))
    return [a, b], kfs, T


def _render_with(ply, T, grid):
    import torch
    from tomgs_recon.mapping.appearance import apply_appearance
    from tomgs_recon.mapping.submap_tone import render_gray
    g, al = render_gray(ply, T[None], TONE_CAM, "cpu")
    return apply_appearance(torch.as_tensor(g[0]), torch.as_tensor(grid)).numpy(), al[0]


def test_tone_fit_recovers_a_deliberate_tone_difference_and_the_fold_is_exact():
    from tomgs_recon.mapping.submap_tone import ToneConfig, align_submaps, render_gray

    (a, b), kfs, T = _tone_results()
    parts = [{"ply": r["ply"], "frames": r["frames_used"], "appearance": r["appearance"], "sensor_field": None}
             for r in (a, b)]
    poses = dict(zip(kfs, T))
    shared = T[1:3]                                          # frames 2 and 3: mapped by both
    before = [render_gray(p["ply"], shared, TONE_CAM, "cpu")[0].mean() for p in parts]
    assert abs(before[1] - before[0]) > 0.02                 # the same wall, another tone
    out, fit = align_submaps(parts, poses, TONE_CAM, ToneConfig(scale=1.0), backend="cpu")
    assert fit.gain[0] == 1.0 and fit.offset[0] == 0.0      # the first submap is the reference
    assert fit.gain[1] == pytest.approx(1 / 0.8, rel=0.01) and fit.offset[1] == pytest.approx(-0.2 / 0.8, abs=0.01)
    after = [render_gray(p["ply"], shared, TONE_CAM, "cpu")[0] for p in out]
    assert abs(after[1].mean() - after[0].mean()) < 2e-3
    assert np.abs(after[1] - after[0]).max() < 0.02         # the same tone pixel by pixel
    pair = fit.pairs[0]
    assert pair["rms_gap_after"] < 0.1 * pair["rms_gap_before"]
    # B's own frames through its folded terms: unchanged where the wall is opaque (the fold is exact
    # at alpha 1; at alpha 0.99 the black background leaves 1 % of the offset, ~2e-3)
    for j, f in enumerate(b["frames_used"]):
        old, al = _render_with(b["ply"], poses[f], b["appearance"][j])
        new, _ = _render_with(out[1]["ply"], poses[f], out[1]["appearance"][j])
        opaque = al > 0.99
        assert opaque.mean() > 0.9 and np.abs(new - old)[opaque].max() < 2.5e-3


def test_merged_submaps_have_no_tone_seam_after_the_alignment_and_had_one_before():
    from tomgs_recon.mapping.submap_tone import ToneConfig
    from tomgs_recon.stages.map_submaps import merge_results

    results, kfs, T = _tone_results()
    med = np.full(4, 3.0)
    kf_owner = np.array([0, 0, 1, 1])
    truth, _ = _render_with(_wall(), T[1], np.zeros((2, 1, 1), np.float32))   # the frames' own tone
    left = np.zeros(truth.shape, bool)
    left[:, : truth.shape[1] // 2] = True                  # frame 2 sees A's half on the left, B's on the right
    gaps = {}
    for on in (False, True):
        m = merge_results(results, kfs, T, med, TONE_CAM, kf_owner, SubmapConfig(), ToneConfig(enabled=on))
        assert 0 < m["kept"][0] < len(m["ply"]["means"])    # both halves in the merged map
        row = m["appearance"][m["used"].index(2)]
        view, al = _render_with(m["ply"], T[1], row)
        ok = al > 0.99
        err = view - truth
        gaps[on] = abs(err[ok & left].mean() - err[ok & ~left].mean())
        if on:   # one tone: the merged terms centred again, the view as the frames see it
            assert np.abs(m["appearance"][:, :, 0, 0].mean(axis=0)).max() < 1e-5
            assert np.abs(err[ok]).max() < 0.02
            assert m["tone"]["pairs"][0]["rms_gap_after"] < 0.1 * m["tone"]["pairs"][0]["rms_gap_before"]
    assert gaps[False] > 0.05 and gaps[True] < 5e-3


def test_refit_recovers_a_frames_grid_terms_exactly():
    import torch
    from tomgs_recon.mapping.appearance import apply_appearance
    from tomgs_recon.mapping.submap_tone import fit_terms

    rng = np.random.default_rng(3)
    gray = rng.uniform(0.1, 0.9, (24, 40)).astype(np.float32)
    true = (rng.normal(0, 0.1, (2, 3, 5))).astype(np.float32)
    target = apply_appearance(torch.as_tensor(gray), torch.as_tensor(true)).numpy()
    got = fit_terms(gray, target, np.zeros((2, 3, 5)), prior=1e-6)
    assert np.abs(got - true).max() < 1e-3                  # the same bilinear fields as the renderer's
    # a cell with no usable pixel keeps the terms it had
    mask = np.ones(gray.shape, bool)
    mask[:, :12] = False                                    # every pixel the first cell column weighs
    start = np.full((2, 3, 5), 0.05)
    part = fit_terms(gray, target, start, prior=0.01, mask=mask)
    assert np.abs(part[:, :, 0] - 0.05).max() < 1e-6
    fitted = apply_appearance(torch.as_tensor(gray), torch.as_tensor(part.astype(np.float32))).numpy()
    assert np.sqrt(((fitted - target)[mask] ** 2).mean()) < 5e-3   # the frame where it has pixels
