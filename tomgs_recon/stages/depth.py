"""``tomgs depth WS``: ``WS/enhanced`` -> ``WS/priors/NNNNNN.npy`` + previews + ``meta.json``.

Models (``--model``):

* ``depth-anything-v2[-small|-base|-large]``, ``zoedepth[-nyu|-kitti|-nyu-kitti]``: transformers,
  strictly offline, from ``--weights DIR`` or the Hugging Face cache (:mod:`tomgs_recon.depth.hf`);
* ``metric3d[-vit-small|-vit-large|-vit-giant2|-convnext-large]``: local Metric3D clone
  (``--code``) + checkpoint (``--weights``) (:mod:`tomgs_recon.depth.metric3d`);
* ``external``: maps produced elsewhere (``--from DIR``; ``.npy``, 16-bit ``.png`` + ``--scale``,
  ``.pfm``, ``.exr``), matched by stem and resized to the working resolution;
* ``none``: no priors. The stage then **removes** ``WS/priors``: later stages use priors exactly
  when ``WS/priors/meta.json`` exists (``tomgs_formats.priors.read_priors`` returns ``None``).

Maps are float32 at the working resolution (``camera.json``); ``meta.json`` records
``model``, ``kind`` (depth | disparity), ``metric``, ``weights_sha1`` and the frame count. The whole
folder is written inside ``atomic_dir``, so an interrupted run never leaves a finished-looking one.
"""
from __future__ import annotations

import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tomgs_formats.depthmaps import write_depth
from tomgs_formats.frames import read_camera, read_enhanced, read_frames
from tomgs_formats.manifest import StageResult, run_stage
from tomgs_formats.priors import (EXTERNAL_META, files_sha1, find_hf_snapshot, hf_weight_files, list_prior_maps,
                                  read_external_meta, read_hf_config, read_prior_map, resolve_hf_weights,
                                  resolve_metric3d, write_priors_meta)
from tomgs_formats.weights import read_state_dict
from tomgs_formats.workspace import Workspace, atomic_dir, frame_stem
from tomgs_recon.depth.base import LocalWeights, build_backend, resolve_model
from tomgs_recon.depth.external import match_maps, prepare_map, resolve_kind, resolve_scale
from tomgs_recon.errors import InputError, MissingArtifactError
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar



@dataclass
class DepthConfig:
    model: str = "depth-anything-v2"
    """the paper fuses a pretrained mono-depth net (Depth Anything named)"""
    weights: str | None = None
    """HF model folder / Metric3D checkpoint; None: HF cache"""
    code_dir: str | None = None
    """Metric3D only: local clone holding hubconf.py"""
    from_dir: str | None = None
    """external only: folder of maps"""
    prior_kind: str | None = None
    """external only: depth | disparity (or DIR/meta.json)"""
    scale: float | None = None
    """external 16-bit PNG: value = stored / scale"""
    metric: bool | None = None
    """external only: values in metres (default: DIR/meta.json, else no)"""
    device: str = "cpu"
    """cpu | cuda"""
    batch: int = 4
    """frames per network call"""
    input_size: int | None = None
    """transformers: processor target size (DA-V2 518); None = model's own"""
    preview: bool = True
    """colour-mapped NNNNNN.png beside every map"""
    resize_priors: bool = False
    """external only: also stretch maps of another aspect ratio"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("prior_kind", self.prior_kind, ("depth", "disparity"), allow_none=True)
        if self.device != "cpu" and not self.device.startswith("cuda"):
            raise InputError(f"--device {self.device!r}: expected cpu or cuda")
        checks.at_least("batch", self.batch, 1)
        checks.at_least("input_size", self.input_size, 1, allow_none=True)
        if self.model != "external" and (self.from_dir is not None or self.prior_kind is not None
                                         or self.scale is not None):
            raise InputError(f"--from/--prior-kind/--scale only apply to --model external (got --model {self.model})")


def check_prior_size(path: Path, shape: tuple[int, int], cam, resize: bool) -> None:
    """A map is resized to the working size only when it shows the same view.

    Same aspect ratio as the frames (within 1 %: a network's or the input's resolution): resized,
    and the caller warns once per size. Another aspect ratio means another crop or camera: refused
    unless ``resize`` (``--resize-priors``), and then stretched.
    """
    if len(shape) != 2 or min(shape) < 2:
        raise InputError(f"{path}: prior map of shape {tuple(shape)} (a 2-D map is expected)")
    h, w = shape
    if abs((w / h) / (cam.width / cam.height) - 1.0) > 0.01 and not resize:
        raise InputError(f"{path}: prior is {w}x{h}, another aspect ratio than the {cam.width}x{cam.height} "
                         "frames (another crop or camera?); pass --resize-priors to stretch it anyway")


def _local_weights(spec, cfg: DepthConfig) -> LocalWeights:
    """Find (and, for a checkpoint, read) the network's weights: never downloaded, never executed."""
    if spec.family == "hf":
        folder = resolve_hf_weights(spec.name, spec.model_id, cfg.weights)
        present, _ = hf_weight_files(folder)
        return LocalWeights(folder, files_sha1(present), config=read_hf_config(folder))
    code, ckpt = resolve_metric3d(spec.name, cfg.weights, cfg.code_dir, spec.checkpoint)
    return LocalWeights(ckpt, files_sha1([ckpt]), code=code, state=read_state_dict(ckpt, "Metric3D checkpoint"))


def _load_frames(ws: Workspace):
    frames = read_frames(ws)
    cam = read_camera(ws)
    if not frames:
        raise InputError(f"{ws.frames_json}: no frames")
    return frames, cam




def _map_stats(maps: list[np.ndarray]) -> dict:
    allv = np.concatenate([m[m > 0].ravel()[::97] for m in maps]) if maps else np.zeros(0)
    if allv.size == 0:
        return {"valid_pct": 0.0}
    valid = float(np.mean([np.mean(m > 0) for m in maps])) * 100
    return {"valid_pct": round(valid, 2), "value_p50": float(np.median(allv)),
            "value_p2": float(np.percentile(allv, 2)), "value_p98": float(np.percentile(allv, 98))}


def _run_network(ws: Workspace, cfg: DepthConfig, backend, frames, cam, out: Path) -> dict:
    n = len(frames)
    bs = max(1, int(cfg.batch))
    samples: list[np.ndarray] = []
    t_net = 0.0
    t0 = time.perf_counter()
    with progress_bar(f"depth {backend.info.model}") as bar:
        for s in range(0, n, bs):
            chunk = frames[s:s + bs]
            batch = np.stack([read_enhanced(ws, f.index, (cam.height, cam.width)) for f in chunk])
            t1 = time.perf_counter()
            maps = backend.predict(batch)
            t_net += time.perf_counter() - t1
            if maps.shape != batch.shape or not np.isfinite(maps).all():
                raise InputError(f"{backend.info.model}: bad prediction for frames {chunk[0].index}.."
                                 f"{chunk[-1].index} (shape {maps.shape}, finite {np.isfinite(maps).all()})")
            for f, m in zip(chunk, maps):
                write_depth(ws.prior_frame(f.index, out), m, preview=cfg.preview)
                if len(samples) < 64:
                    samples.append(m)
            bar(s + len(chunk), n, "")
    info = backend.info
    meta = {"model": info.model, "model_id": info.model_id, "model_type": info.model_type,
            "kind": info.kind, "metric": bool(info.metric), "weights": info.weights,
            "weights_sha1": info.weights_sha1, "frames": n, "width": cam.width, "height": cam.height,
            "input_size": list(info.input_size) if info.input_size else None, "device": cfg.device,
            "stems": [frame_stem(f.index) for f in frames], **({"extra": info.extra} if info.extra else {})}
    write_priors_meta(out / ws.priors_meta_json.name, meta)
    total = time.perf_counter() - t0
    return {"model": info.model, "kind": info.kind, "metric": bool(info.metric), "frames": n,
            "frames_per_s": round(n / max(t_net, 1e-9), 3), "total_frames_per_s": round(n / max(total, 1e-9), 3),
            "batch": bs, "device": cfg.device,
            "input": f"{info.input_size[1]}x{info.input_size[0]}" if info.input_size else "",
            **_map_stats(samples)}


def _run_external(ws: Workspace, cfg: DepthConfig, frames, cam, out: Path) -> dict:
    src = Path(cfg.from_dir)
    meta_in = read_external_meta(src) or {}
    meta_path = str(src / EXTERNAL_META)
    kind = resolve_kind(cfg.prior_kind, meta_in.get("kind"), meta_path)
    scale = resolve_scale(cfg.scale, meta_in.get("scale"), meta_path)
    metric = cfg.metric if cfg.metric is not None else bool(meta_in.get("metric", False))
    available = list_prior_maps(src, meta_in.get("format"))
    paths = match_maps([(frame_stem(f.index), f.name, f.source) for f in frames], available, str(src))
    n_bad = 0
    resized_from: set[tuple[int, int]] = set()
    samples: list[np.ndarray] = []
    t0 = time.perf_counter()
    with progress_bar(f"depth import {src.name}") as bar:
        for i, (f, p) in enumerate(zip(frames, paths)):
            raw = read_prior_map(p, scale)
            if raw.shape != (cam.height, cam.width):
                check_prior_size(p, raw.shape, cam, cfg.resize_priors)
                if raw.shape not in resized_from:
                    logging.getLogger("tomgs").warning(
                        f"{p}: prior maps are {raw.shape[1]}x{raw.shape[0]}, resized to the working "
                        f"{cam.width}x{cam.height}")
                resized_from.add(raw.shape)
            m, bad = prepare_map(raw, cam.width, cam.height)
            n_bad += bad
            write_depth(ws.prior_frame(f.index, out), m, preview=cfg.preview)
            if len(samples) < 64:
                samples.append(m)
            bar(i + 1, len(frames), "")
    meta = {"model": "external", "model_id": str(src.resolve()), "model_type": "external", "kind": kind,
            "metric": bool(metric), "weights": str(src.resolve()), "weights_sha1": "", "frames": len(frames),
            "width": cam.width, "height": cam.height, "scale": scale,
            "resized_from": sorted([list(s) for s in resized_from]),
            "sources": [p.name for p in paths], "stems": [frame_stem(f.index) for f in frames]}
    write_priors_meta(out / ws.priors_meta_json.name, meta)
    dt = time.perf_counter() - t0
    return {"model": "external", "kind": kind, "metric": bool(metric), "frames": len(frames),
            "frames_per_s": round(len(frames) / max(dt, 1e-9), 3), "invalid_input_px": n_bad,
            "resized": bool(resized_from), **_map_stats(samples)}


def run(ws: Workspace, cfg: DepthConfig, force: bool = False) -> StageResult:
    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    cfg.check()
    inputs: list[Path] = [ws.frames_json, ws.camera_json]
    model = cfg.model
    if model == "none":
        def work_none() -> dict:
            if ws.priors_dir.exists():      # rename first: a killed removal leaves no WS/priors
                gone = ws.priors_dir.with_name(f".{ws.priors_dir.name}.old-none.tmp")
                shutil.rmtree(gone, ignore_errors=True)
                ws.priors_dir.rename(gone)
                shutil.rmtree(gone, ignore_errors=True)
            return {"model": "none", "frames": 0}
        return run_stage(ws, "depth", asdict(cfg), inputs=inputs, outputs=[], work=work_none, force=force)

    if model == "external":
        if not cfg.from_dir:
            raise InputError("--model external needs --from DIR (the folder of imported maps)")
        inputs.append(Path(cfg.from_dir))
        frames, cam = _load_frames(ws)

        def work_ext() -> dict:
            with atomic_dir(ws.priors_dir) as out:
                return _run_external(ws, cfg, frames, cam, out)
        return run_stage(ws, "depth", asdict(cfg), inputs=inputs, outputs=[ws.priors_meta_json],
                         work=work_ext, force=force)

    spec = resolve_model(model)              # unknown names fail here, before any loading
    frames, cam = _load_frames(ws)
    if not ws.enhanced_dir.is_dir():
        raise MissingArtifactError(f"{ws.enhanced_dir}: missing (run `tomgs enhance` first)")
    inputs.append(ws.enhanced_dir)

    def work_net() -> dict:
        t0 = time.perf_counter()
        backend = build_backend(spec.name, _local_weights(spec, cfg), device=cfg.device,
                                input_size=cfg.input_size, fx=cam.fx)
        load_s = time.perf_counter() - t0
        with atomic_dir(ws.priors_dir) as out:
            figs = _run_network(ws, cfg, backend, frames, cam, out)
        return {**figs, "load_s": round(load_s, 2)}

    # the weights are part of what the stage depends on (the folder fingerprint is cheap)
    if cfg.weights:
        inputs.append(Path(cfg.weights))
    elif spec.family == "hf" and find_hf_snapshot(spec.model_id) is not None:
        inputs.append(find_hf_snapshot(spec.model_id))
    if cfg.code_dir:
        inputs.append(Path(cfg.code_dir))
    return run_stage(ws, "depth", asdict(cfg), inputs=inputs, outputs=[ws.priors_meta_json],
                     work=work_net, force=force)
