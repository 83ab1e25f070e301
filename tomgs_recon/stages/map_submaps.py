"""``tomgs map --submaps auto|N``: the mapping keyframes split into overlapping submaps, each mapped
on its own from the fixed poses and merged into one map (``tomgs_recon.mapping.submaps``).

Each submap is a resumable unit in ``WS/map/submaps/NN/``: ``checkpoint.npz`` while it maps (a
killed run resumes it), ``result.npz`` once finished (a rerun whose key, i.e. the stage's inputs
and parameters and the submap's views, is unchanged reuses it without mapping again). The
submaps are mapped one after the other through :func:`map_submap`, a top-level function of one
plain :class:`SubmapTask` (arrays, dataclasses, paths: picklable), so a parallel executor can send
them elsewhere unchanged.

What the merge keeps consistent with a single map:

* **Gaussians**: each one is kept only by the submap owning its centre
  (:func:`~tomgs_recon.mapping.submaps.point_owner`), so an overlap is not doubled.
* **Mapping views** (``map/frames.json``): the union of every submap's used views; held-out frames
  are never a mapping view of any submap (the stage drops them before the split), so render/eval
  pick the same held-out views as for a single map.
* **Tone** (:func:`align_tones`): each submap centres its own per-frame terms, so each carries the
  mean tone of the frames it mapped. Before the merge every submap's Gaussians get one gain and
  offset fitted on the keyframes submaps share (each rendered alone there), and the inverse is
  folded into that submap's terms (``tomgs_recon.mapping.submap_tone``); then every mapping
  frame's terms are fitted again to the merged map (:func:`refit_terms`: what the per-frame grids
  absorbed differs locally between submaps), and the merged terms are centred again. So every
  frame's terms see the merged Gaussians, and a held-out view that shows several submaps'
  Gaussians gets terms made for them.
* **Appearance** (``map/appearance.npz``): one row per used frame, taken from the submap that owns
  the frame (a keyframe's owner; a support view goes with the keyframe nearest in time), or else
  the first submap that used it. A radiometric map's camera-fixed sensor field is the mean
  of the submaps' fields weighted by the keyframes they own, each frame's drift amplitude from its
  row's submap.
* **Proxy depth, radiometric normalisation, fixed pattern**: computed once for the whole sequence
  by the stage before the split, so every submap fits the same targets.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from tomgs_formats.checkpoint import load_checkpoint, save_checkpoint
from tomgs_formats.depthmaps import read_depth
from tomgs_formats.frames import read_enhanced, read_frames, read_raw
from tomgs_formats.images import read_image
from tomgs_formats.submaps import read_submap_result, write_submap_result
from tomgs_formats.workspace import Workspace, clean_stale_tmp
from tomgs_recon.enhance.nuc import apply_fixed_pattern
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.mapping.map_config import MapConfig
from tomgs_recon.mapping.mapper import train_map
from tomgs_recon.mapping.radiometry import Radiometry
from tomgs_recon.mapping.submap_tone import (ToneConfig, ToneFit, align_submaps, apply_tone, fit_terms,
                                             fold_terms, recentre, render_gray)
from tomgs_recon.mapping.submaps import (SubmapConfig, keyframe_owner, merge_arrays, point_owner,
                                         split_keyframes)
from tomgs_recon.mapping.views import ViewSource
from tomgs_recon.stages.progress import progress_bar, warn

CHECKPOINT_VERSION = 2  # same mapper state layout as the single map's checkpoint


@dataclass
class SubmapTask:
    """Everything one submap's mapping needs (plain data, so it can be sent to another process)."""

    ws_root: str
    index: int
    count: int
    """submaps in this run (progress label)"""
    views: list[int]
    """frame indices in time order: keyframes and support views"""
    support: list[bool]
    """per view: photometric-only support view"""
    T_cw: np.ndarray
    """[V,4,4] fixed poses of the views"""
    camera: PinholeCamera
    mapper: MapConfig
    key: str
    """fingerprint: result.npz / checkpoint.npz with another key are stale"""
    radiometry: Radiometry | None = None
    """radiometric target: the sequence-wide normalisation ..."""
    pattern: np.ndarray | None = None
    """... and fixed pattern (None: enhanced frames)"""
    pixel_mask: np.ndarray | None = None
    force: bool = False
    """map again even if a finished result has this key"""
    progress: bool = True


def _view_image(ws: Workspace, frames, task: SubmapTask, k: int) -> np.ndarray:
    if task.radiometry is None:
        return read_enhanced(ws, k, (task.camera.height, task.camera.width)) / np.float32(255)
    return task.radiometry.normalise(apply_fixed_pattern(read_raw(ws, frames[k]), task.pattern))


def read_proxy(ws: Workspace, k: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe ``k``'s proxy depth and valid mask as the stage wrote them to ``WS/proxy_depth/``."""
    d = read_depth(ws.proxy_depth(k))
    v = read_image(ws.proxy_valid(k)) > 127
    if d.shape != shape or v.shape != shape:
        raise InputError(f"{ws.proxy_depth(k)}: {d.shape[1]}x{d.shape[0]}, camera is {shape[1]}x{shape[0]}")
    return d, v


def workspace_views(ws: Workspace, views: list[int], support: list[bool], shape: tuple[int, int],
                    image) -> ViewSource:
    """The mapping views ``views`` (frame indices) read from the workspace when the mapper asks:
    ``image(k)`` for frame k's target, the proxy depth files for keyframes, none for support views."""
    blank = (np.zeros(shape, np.float32), np.zeros(shape, bool))
    views, support = [int(v) for v in views], [bool(s) for s in support]
    return ViewSource(len(views), shape[0], shape[1], lambda i: image(views[i]),
                      lambda i: blank if support[i] else read_proxy(ws, views[i], shape))


def _finished(ws: Workspace, index: int, key: str) -> dict | None:
    """The submap's result when it exists with ``key`` (a malformed one is mapped again, warned)."""
    path = ws.submap_result(index)
    if not path.exists():
        return None
    try:
        res = read_submap_result(path)
    except InputError as e:
        warn(f"{e}; the submap is mapped again")
        return None
    return res if res["key"] == key else None


def map_submap(task: SubmapTask) -> dict:
    """Map one submap (or reuse its finished result) and return the result (``tomgs_formats.submaps``
    layout, plus ``"reused"``). Reads the views and proxy depths from the workspace, writes only
    inside ``WS/map/submaps/NN/``."""
    ws = Workspace(task.ws_root)
    if not task.force:
        done = _finished(ws, task.index, task.key)
        if done is not None:
            done["reused"] = True
            return done
    folder = ws.submap_dir(task.index)
    folder.mkdir(parents=True, exist_ok=True)
    clean_stale_tmp(folder)
    ck = ws.submap_checkpoint(task.index)
    resume = None
    if ck.exists() and not task.force:
        try:
            state = load_checkpoint(ck)
            if isinstance(state, dict) and state.get("version") == CHECKPOINT_VERSION and state.get("key") == task.key:
                resume = state["mapper"]
        except InputError as e:
            warn(f"{e}; submap {task.index} starts from the beginning")
    frames = read_frames(ws) if task.radiometry is not None else None
    shape = (task.camera.height, task.camera.width)
    source = workspace_views(ws, task.views, task.support, shape, lambda k: _view_image(ws, frames, task, k))

    def save_ck(st: dict) -> None:
        save_checkpoint(ck, {"version": CHECKPOINT_VERSION, "key": task.key, "mapper": st})

    with progress_bar(f"map {task.index + 1}/{task.count}", task.progress) as bar:
        model, log = train_map(source, np.asarray(task.T_cw), None, None, task.camera,
                               task.mapper, progress=bar, resume_state=resume, checkpoint_cb=save_ck,
                               pixel_mask=task.pixel_mask, support=np.asarray(task.support, bool))
    views = task.views
    kept = log["keyframes_used"]
    app, field, drift = log.pop("appearance"), log.pop("sensor_field", None), log.pop("sensor_drift", None)
    result = {
        "key": task.key, "index": task.index, "ply": model.to_ply_arrays(),
        "frames_used": [views[i] for i in kept], "frames_dropped": [views[i] for i in log["keyframes_dropped"]],
        "support_used": [views[i] for i in log["support_used"]],
        "appearance": None if app is None else np.asarray(app)[kept], "cell_px": int(log["appearance_cell_px"]),
        "sensor_field": field, "drift": None if drift is None else np.asarray(drift)[kept], "log": dict(log),
    }
    write_submap_result(ws.submap_result(task.index), result)
    ck.unlink(missing_ok=True)
    result["reused"] = False
    return result


# --- the stage side: split, tasks, merge ---------------------------------------------------------
def median_depth(proxy: np.ndarray, valid: np.ndarray) -> float:
    """A keyframe's median valid proxy depth (1.0 when none): its anchor and ownership range."""
    m = valid & (proxy > 0)
    return float(np.median(proxy[m])) if m.any() else 1.0


def _support_views(kfs: list[int], support: list[int], views_kf: set[int]) -> list[int]:
    """Support views that follow one of the submap's keyframes (up to the next keyframe)."""
    arr = np.asarray(kfs)
    out = []
    for v in support:
        p = int(np.searchsorted(arr, v)) - 1    # the last keyframe before v
        if p >= 0 and kfs[p] in views_kf:
            out.append(v)
    return out


def _frame_owner(kfs: list[int], kf_owner: np.ndarray, frame: int) -> int:
    """The submap owning ``frame``: its keyframe's owner, or that of the keyframe nearest in time."""
    return int(kf_owner[int(np.abs(np.asarray(kfs) - frame).argmin())])


def plan_submaps(kfs: list[int], support: list[int], T_all: np.ndarray, med: np.ndarray,
                 pts: list[np.ndarray], cam: PinholeCamera, n: int, cfg: SubmapConfig):
    """(submaps over the keyframes, per submap the sorted frame views, per submap the support flags,
    keyframe owners [K], keyframe median depths [K]) from each keyframe's :func:`median_depth` ``med``
    [K] and depth samples ``pts`` (:func:`~tomgs_recon.mapping.submaps.sample_points`), which the
    stage takes while it computes the proxy depths (it holds no keyframe's depth map after)."""
    med = np.asarray(med, np.float64)
    subs = split_keyframes(T_all[kfs], med, n, cfg.overlap, pts, cam.K, (cam.width, cam.height),
                           cfg.covis_min, cfg.depth_ratio)
    views, flags = [], []
    for s in subs:
        kf_views = {kfs[i] for i in s.views}
        sup = _support_views(kfs, support, kf_views)
        v = sorted(kf_views | set(sup))
        views.append(v)
        flags.append([k not in kf_views for k in v])
    return subs, views, flags, keyframe_owner(subs, len(kfs)), med


def submap_key(stage_key: str, index: int, views: list[int]) -> str:
    return hashlib.sha1(f"{stage_key}|{index}|{views}".encode()).hexdigest()


def align_tones(results: list[dict], kfs: list[int], T_kf: np.ndarray, cam: PinholeCamera,
                tone: ToneConfig | None = None) -> tuple[list[dict], ToneFit]:
    """The finished submaps brought into one tone (``tomgs_recon.mapping.submap_tone``), fitted on
    the keyframes they share (their poses are the ones the stage has here): copies of the results
    with the Gaussians' gray and the terms that see them transformed."""
    poses = {int(k): np.asarray(T) for k, T in zip(kfs, T_kf)}
    parts = [{"ply": r["ply"], "frames": r["frames_used"], "appearance": r["appearance"],
              "sensor_field": r["sensor_field"]} for r in results]
    aligned, fit = align_submaps(parts, poses, cam, tone, backend=results[0]["log"].get("backend", "auto"))
    out = []
    for r, a in zip(results, aligned):
        out.append(dict(r, ply=a["ply"], appearance=a["appearance"], sensor_field=a["sensor_field"]))
    return out, fit


def _recentre(merged: dict) -> tuple[float, float]:
    """Centre the merged map's terms again (the field when there is one, else the per-frame grids),
    moving the overall tone into the Gaussians as a single map has it; returns the (gain, offset)."""
    terms = merged["sensor_field"] if merged["sensor_field"] is not None else merged["appearance"]
    if terms is None:
        return 1.0, 0.0
    g, o = recentre(terms)
    if not (np.isfinite(g) and np.isfinite(o) and g > 0):
        return 1.0, 0.0
    merged["ply"] = dict(merged["ply"], gray=apply_tone(merged["ply"]["gray"], g, o))
    key = "sensor_field" if merged["sensor_field"] is not None else "appearance"
    merged[key] = fold_terms(merged[key], g, o)
    return g, o


def refit_terms(merged: dict, tasks: list[SubmapTask], cam: PinholeCamera, tone: ToneConfig,
                backend: str = "auto") -> dict:
    """Every mapping frame's per-frame terms fitted again to the merged map (Refit in
    ``tomgs_recon.mapping.submap_tone``): the frame's image (read as its submap read it) against the
    merged Gaussians rendered alone at its pose, one frame at a time. Returns figures (frames, the
    mean squared error of the frames before -> after)."""
    if merged["appearance"] is None or not tasks:
        return {}
    import torch

    from tomgs_recon.mapping.appearance import apply_appearance, apply_sensor_field

    ws = Workspace(tasks[0].ws_root)
    frames = read_frames(ws) if tasks[0].radiometry is not None else None
    poses = {int(v): T for t in tasks for v, T in zip(t.views, np.asarray(t.T_cw))}
    app = np.array(merged["appearance"])
    err0 = err1 = 0.0
    for i, f in enumerate(merged["used"]):
        gray, _ = render_gray(merged["ply"], poses[int(f)][None], cam, backend)
        g = torch.as_tensor(gray[0])
        if merged["sensor_field"] is not None:
            g = apply_sensor_field(g, torch.as_tensor(merged["sensor_field"]), float(merged["drift"][i]))
        target = _view_image(ws, frames, tasks[0], int(f))
        before = apply_appearance(g, torch.as_tensor(app[i])).numpy()
        new = fit_terms(g.numpy(), target, app[i], tone.refit_prior, tasks[0].pixel_mask).astype(app.dtype)
        after = apply_appearance(g, torch.as_tensor(new)).numpy()
        m = np.ones(target.shape, bool) if tasks[0].pixel_mask is None else tasks[0].pixel_mask
        err0 += float(((before - target)[m] ** 2).mean())
        err1 += float(((after - target)[m] ** 2).mean())
        app[i] = new
    merged["appearance"] = app
    n = max(len(merged["used"]), 1)
    return {"frames": len(merged["used"]), "mse_before": round(err0 / n, 6), "mse_after": round(err1 / n, 6)}


def merge_results(results: list[dict], kfs: list[int], T_kf: np.ndarray, med: np.ndarray, cam: PinholeCamera,
                  kf_owner: np.ndarray, cfg: SubmapConfig, tone: ToneConfig | None = None,
                  tasks: list[SubmapTask] | None = None) -> dict:
    """One map from finished submaps: ``ply`` arrays, ``used``/``dropped``/``support_used`` frames,
    ``appearance`` [U,...] (or None), ``cell_px``, ``sensor_field``, ``drift`` [U], per-submap counts,
    ``tone`` (the per-submap gain/offset and the gaps on shared keyframes before and after; with the
    submaps' ``tasks``, which say where each frame's image and pose are, also the Refit's figures)."""
    tone = tone or ToneConfig()
    results, fit = align_tones(results, kfs, T_kf, cam, tone)
    keep, owned_counts = [], []
    for r in results:
        own = point_owner(r["ply"]["means"], T_kf, med, cam.K, (cam.width, cam.height), kf_owner, cfg.depth_ratio)
        keep.append(own == r["index"])
        owned_counts.append(int((kf_owner == r["index"]).sum()))
    ply = merge_arrays([r["ply"] for r in results], keep)
    used = sorted({f for r in results for f in r["frames_used"]})
    support_used = sorted({f for r in results for f in r["support_used"]})
    dropped = sorted({f for r in results for f in r["frames_dropped"]} - set(used))
    by_index = {r["index"]: r for r in results}
    src = []   # per used frame: (result, row) its appearance comes from
    for f in used:
        r = by_index.get(_frame_owner(kfs, kf_owner, f))
        if r is None or f not in r["frames_used"]:
            r = next(x for x in results if f in x["frames_used"])
        src.append((r, r["frames_used"].index(f)))
    app = None if results[0]["appearance"] is None else np.stack([r["appearance"][i] for r, i in src])
    field = drift = None
    if results[0]["sensor_field"] is not None:
        w = np.asarray(owned_counts, np.float64)
        field = np.tensordot(w / w.sum(), np.stack([r["sensor_field"] for r in results]), axes=1).astype(np.float32)
        drift = np.array([r["drift"][i] for r, i in src], np.float32)
    merged = {"ply": ply, "used": used, "dropped": dropped, "support_used": support_used, "appearance": app,
              "cell_px": results[0]["cell_px"], "sensor_field": field, "drift": drift,
              "kept": [int(k.sum()) for k in keep], "gaussians": [len(k) for k in keep]}
    refit = refit_terms(merged, tasks, cam, tone, results[0]["log"].get("backend", "auto")) \
        if tone.enabled and tone.refit and tasks else {}
    g, o = _recentre(merged)
    merged["tone"] = {"refit": refit,"gain": [round(float(x) * g, 5) for x in fit.gain],
                      "offset": [round(float(x) * g + o, 5) for x in fit.offset],
                      "pairs": [{k: (round(v, 5) if isinstance(v, float) else v) for k, v in p.items()}
                                for p in fit.pairs]}
    return merged


def merged_log(results: list[dict], merged: dict) -> dict:
    """A train log for the merged map: the submaps' per-iteration curves one after the other, their
    timing summed, and one summary per submap under ``submaps``."""
    out: dict = {k: [] for k in ("iter", "phase", "loss", "l1", "depth_l1", "messages")}
    offset, seconds, renders, render_s = 0, 0.0, 0, 0.0
    subs = []
    for r, kept, total in zip(results, merged["kept"], merged["gaussians"]):
        lg = r["log"]
        it = [int(i) + offset for i in lg["iter"]]
        out["iter"] += it
        for k in ("phase", "loss", "l1", "depth_l1"):
            out[k] += list(lg[k])
        out["messages"] += list(lg.get("messages", []))
        offset = (it[-1] + 1) if it else offset
        seconds += float(lg["seconds"])
        renders += int(lg["renders"])
        render_s += float(lg["render_seconds"])
        subs.append({"index": r["index"], "views": len(r["frames_used"]) + len(r["frames_dropped"]),
                     "frames_used": len(r["frames_used"]), "gaussians": total, "gaussians_kept": kept,
                     "seconds": round(float(lg["seconds"]), 1), "resumed": bool(lg["resumed"]),
                     "reused": bool(r["reused"])})
    out.update({"seconds": seconds, "renders": renders, "render_seconds": render_s,
                "render_ms": 1000.0 * render_s / max(renders, 1), "backend": results[0]["log"]["backend"],
                "resumed": any(s["resumed"] or s["reused"] for s in subs), "gaussians": len(merged["ply"]["means"]),
                "submaps": subs, "submap_tone": merged.get("tone")})
    return out

