"""Monocular depth-prior files: imported maps, ``WS/priors/meta.json`` and model-weight layouts.

Imported (``external``) maps
----------------------------
A folder of per-frame maps produced elsewhere, one file per frame, matched to frames by file stem:

* ``.npy``  float (H, W) array (``np.save``), values as declared (depth or disparity);
* ``.pfm``  Portable Float Map (``Pf`` gray or ``PF`` colour -> first channel), any byte order;
* ``.png``  8- or 16-bit single-channel PNG; **value = stored / scale** (``--scale``; the usual
  depth-PNG convention: KITTI 256, TUM 5000); stored 0 stays 0 (invalid);
* ``.exr``  only if this OpenCV was built with OpenEXR (``OPENCV_IO_ENABLE_OPENEXR=1`` is set
  before the first read); otherwise a one-line error says to convert to ``.npy``/``.pfm``.

An optional ``DIR/meta.json`` (written e.g. by ``tomgs simulate``) declares
``{"kind": "depth"|"disparity", "metric": bool, "format": "npy"|"png16"|"pfm"|"exr", "scale": S}``.
When several files share a stem, the float formats win (``.npy`` > ``.pfm`` > ``.exr`` > ``.png``)
so the colour previews written beside ``.npy`` maps are never mistaken for maps.

``WS/priors/meta.json``
-----------------------
``{"model", "model_id", "kind": "depth"|"disparity", "metric": bool, "weights", "weights_sha1",
"frames", "width", "height", "stems", ...}``. ``tomgs depth --model none`` leaves **no**
``WS/priors`` folder at all: later stages run without priors exactly when
``ws.priors_meta_json`` does not exist (:func:`read_priors` returns ``None``).

Model weight layouts
--------------------
* Hugging Face model folder (``--weights DIR`` or a populated HF cache snapshot): ``config.json``,
  ``preprocessor_config.json`` and ``model.safetensors`` (or ``pytorch_model.bin``, or a
  ``*.index.json`` with every shard it lists). The cache is ``$HF_HUB_CACHE``, else
  ``$HF_HOME/hub``, else ``$XDG_CACHE_HOME/huggingface/hub``, else ``~/.cache/huggingface/hub``,
  laid out as ``models--ORG--NAME/snapshots/<rev>/`` (``refs/main`` names the revision).
* Metric3D: a local clone of its code (``hubconf.py`` at the top) and the checkpoint ``.pth``.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np

from tomgs_formats.fileio import read_json
from tomgs_formats.workspace import Workspace, atomic_file, frame_stem, write_text_atomic
from tomgs_recon.errors import InputError, MissingWeightsError

PRIOR_KINDS = ("depth", "disparity")
MAP_EXTENSIONS = (".npy", ".pfm", ".exr", ".png")          # precedence order on stem clashes
FORMAT_EXTENSIONS = {"npy": ".npy", "pfm": ".pfm", "exr": ".exr", "png16": ".png", "png": ".png"}
EXTERNAL_META = "meta.json"


# ------------------------------------------------------------------------------------------
# PFM
# ------------------------------------------------------------------------------------------
def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file as float32 (H, W) (``Pf``) or (H, W, 3) (``PF``), top row first."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from e
    # header: 3 whitespace-separated tokens after the magic: width height scale
    m = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if m is None:
        raise InputError(f"{path}: not a PFM file (bad header)")
    channels = 3 if m.group(1) == b"PF" else 1
    w, h = int(m.group(2)), int(m.group(3))
    try:
        scale = float(m.group(4))
    except ValueError as e:
        raise InputError(f"{path}: bad PFM scale {m.group(4)!r}") from e
    dtype = "<f4" if scale < 0 else ">f4"
    n = w * h * channels
    body = data[m.end():]
    if len(body) < 4 * n:
        raise InputError(f"{path}: truncated PFM ({len(body)} bytes of data, need {4 * n})")
    arr = np.frombuffer(body[: 4 * n], dtype=dtype).astype(np.float32)
    arr = arr.reshape((h, w, channels) if channels == 3 else (h, w))
    return np.ascontiguousarray(arr[::-1])                     # PFM stores the bottom row first


def write_pfm(path: str | Path, arr: np.ndarray) -> None:
    """Write a float (H, W) or (H, W, 3) array as little-endian PFM, atomically."""
    a = np.asarray(arr, dtype="<f4")
    if a.ndim == 2:
        magic = b"Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"{path}: PFM needs (H, W) or (H, W, 3), got shape {a.shape}")
    h, w = a.shape[:2]
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(magic + b"\n" + f"{w} {h}\n-1.0\n".encode())
            f.write(np.ascontiguousarray(a[::-1]).tobytes())


# ------------------------------------------------------------------------------------------
# EXR support (depends on how OpenCV was built)
# ------------------------------------------------------------------------------------------
def exr_support() -> tuple[bool, str]:
    """(supported, reason). Sets ``OPENCV_IO_ENABLE_OPENEXR=1`` (read by OpenCV at the first EXR use)."""
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    info = cv2.getBuildInformation()
    m = re.search(r"OpenEXR:\s*(\S+)", info)
    if m is None or m.group(1).upper() == "NO":
        return False, f"this OpenCV {cv2.__version__} was built without OpenEXR"
    if os.environ.get("OPENCV_IO_ENABLE_OPENEXR", "").lower() not in ("1", "true", "on", "yes"):
        return False, "OPENCV_IO_ENABLE_OPENEXR is disabled in the environment"
    return True, ""


def _read_exr(path: Path) -> np.ndarray:
    ok, reason = exr_support()
    if not ok:
        raise InputError(f"{path}: cannot read .exr ({reason}); convert the maps to .npy or .pfm")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: unreadable EXR file")
    return img


# ------------------------------------------------------------------------------------------
# Reading one imported map
# ------------------------------------------------------------------------------------------
def read_prior_map(path: str | Path, scale: float | None = None) -> np.ndarray:
    """Read one imported map as float32 (H, W); PNG values are divided by ``scale`` (required).

    Non-finite values are kept (the caller marks them invalid); colour maps raise ``InputError``.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{path}: unreadable .npy map ({e})") from e
        arr = np.squeeze(arr) if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[-1]) else arr
        if arr.ndim != 2 or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise InputError(f"{path}: .npy map must be a 2-D numeric array, got {arr.dtype} {arr.shape}")
        return arr.astype(np.float32)
    if ext == ".pfm":
        arr = read_pfm(path)
        return arr if arr.ndim == 2 else np.ascontiguousarray(arr[:, :, 0])
    if ext == ".exr":
        arr = _read_exr(path)
        if arr.ndim == 3:
            arr = arr[:, :, 0]                                  # depth EXRs replicate gray / use R
        return arr.astype(np.float32)
    if ext == ".png":
        import cv2

        buf = np.fromfile(path, dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        if img is None:
            raise InputError(f"{path}: unreadable PNG map")
        if img.ndim != 2:
            raise InputError(f"{path}: PNG map must be single-channel 16-bit (this one has "
                             f"{img.shape[2]} channels; a colour preview?)")
        if scale is None or not scale > 0:
            raise InputError(f"{path}: PNG maps need --scale S > 0 (value = stored / S), got {scale}")
        return img.astype(np.float32) / np.float32(scale)
    raise InputError(f"{path}: unsupported map type {ext!r} (use .npy, .png, .pfm or .exr)")


def list_prior_maps(folder: str | Path, fmt: str | None = None) -> dict[str, Path]:
    """``{stem: path}`` of every map file in ``folder`` (float formats win stem clashes)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: external prior folder does not exist")
    allowed = MAP_EXTENSIONS
    if fmt is not None:
        if fmt not in FORMAT_EXTENSIONS:
            raise InputError(f"{folder / EXTERNAL_META}: unknown format {fmt!r} "
                             f"(expected one of {sorted(FORMAT_EXTENSIONS)})")
        allowed = (FORMAT_EXTENSIONS[fmt],)
    found: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        ext = p.suffix.lower()
        if not p.is_file() or p.name.startswith(".") or ext not in allowed or p.name == EXTERNAL_META:
            continue
        prev = found.get(p.stem)
        if prev is None or MAP_EXTENSIONS.index(ext) < MAP_EXTENSIONS.index(prev.suffix.lower()):
            found[p.stem] = p
    return found


def write_external_meta(folder: str | Path, meta: dict) -> None:
    """``DIR/meta.json`` of a prior-map folder (what :func:`read_external_meta` reads back)."""
    write_text_atomic(Path(folder) / EXTERNAL_META, json.dumps(meta, indent=1) + "\n")


def read_external_meta(folder: str | Path) -> dict | None:
    """Validated ``DIR/meta.json`` of an imported map folder, or ``None`` when absent."""
    p = Path(folder) / EXTERNAL_META
    if not p.is_file():
        return None
    d = read_json(p, "unreadable meta file")
    if not isinstance(d, dict):
        raise InputError(f"{p}: meta file must hold a JSON object")
    if "kind" in d and d["kind"] not in PRIOR_KINDS:
        raise InputError(f"{p}: kind must be 'depth' or 'disparity', got {d['kind']!r}")
    if "format" in d and d["format"] not in FORMAT_EXTENSIONS:
        raise InputError(f"{p}: unknown format {d['format']!r} (expected one of {sorted(FORMAT_EXTENSIONS)})")
    if "scale" in d and d["scale"] is not None:
        try:
            d["scale"] = float(d["scale"])
        except (TypeError, ValueError) as e:
            raise InputError(f"{p}: scale must be a number, got {d['scale']!r}") from e
    if "metric" in d and not isinstance(d["metric"], bool):
        raise InputError(f"{p}: metric must be true or false, got {d['metric']!r}")
    return d


# ------------------------------------------------------------------------------------------
# WS/priors/meta.json and the stored priors
# ------------------------------------------------------------------------------------------
def write_priors_meta(path: str | Path, meta: dict) -> None:
    """Write a priors ``meta.json`` (``kind`` and ``metric`` are required)."""
    if meta.get("kind") not in PRIOR_KINDS:
        raise ValueError(f"{path}: priors meta needs kind depth|disparity, got {meta.get('kind')!r}")
    if not isinstance(meta.get("metric"), bool):
        raise ValueError(f"{path}: priors meta needs a boolean 'metric'")
    write_text_atomic(path, json.dumps(meta, indent=1))


def read_priors_meta(ws: Workspace) -> dict | None:
    """``WS/priors/meta.json`` as a dict, or ``None`` when the workspace has no priors."""
    p = ws.priors_meta_json
    if not p.exists():
        return None
    d = read_json(p, "unreadable priors meta")
    if d.get("kind") not in PRIOR_KINDS or not isinstance(d.get("metric"), bool):
        raise InputError(f"{p}: priors meta lacks kind depth|disparity or boolean metric")
    return d


def read_priors(ws: Workspace, indices: list[int] | None = None) -> tuple[np.ndarray, dict] | None:
    """``(maps [N, H, W] float32, meta)`` for frame ``indices`` (default: all in meta), or ``None``.

    ``None`` means the workspace has no priors (``tomgs depth --model none`` or never run).
    Values are as ``meta["kind"]`` says; use :func:`tomgs_recon.depth.base.to_disparity` to convert.
    """
    meta = read_priors_meta(ws)
    if meta is None:
        return None
    if indices is None:
        indices = list(range(int(meta.get("frames", 0))))
    maps = [read_prior(ws, i) for i in indices]
    if not maps:
        return np.zeros((0, int(meta.get("height", 0)), int(meta.get("width", 0))), np.float32), meta
    return np.stack(maps), meta


def read_prior(ws: Workspace, index: int) -> np.ndarray:
    """The prior map of frame ``index`` (2-D float32, values as ``meta["kind"]`` says)."""
    from tomgs_formats.depthmaps import read_depth

    p = ws.prior_frame(index)
    if not p.exists():
        raise InputError(f"{p}: prior of frame {index} ({frame_stem(index)}) is missing; rerun `tomgs depth --force`")
    return read_depth(p)


# ------------------------------------------------------------------------------------------
# Model weights on disk
# ------------------------------------------------------------------------------------------
HF_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
HF_INDEX_FILES = ("model.safetensors.index.json", "pytorch_model.bin.index.json")
HF_CONFIG_FILES = ("config.json", "preprocessor_config.json")


def hf_cache_dir() -> Path:
    """The Hugging Face hub cache folder, following the hub's own environment variables."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HUGGINGFACE_HUB_CACHE"):
        return Path(os.environ["HUGGINGFACE_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "huggingface" / "hub"


def find_hf_snapshot(model_id: str) -> Path | None:
    """The cached snapshot folder of ``model_id`` (``refs/main`` first, else the newest), or None."""
    repo = hf_cache_dir() / ("models--" + model_id.replace("/", "--"))
    snaps = repo / "snapshots"
    if not snaps.is_dir():
        return None
    ref = repo / "refs" / "main"
    if ref.is_file():
        cand = snaps / ref.read_text().strip()
        if cand.is_dir():
            return cand
    dirs = sorted((d for d in snaps.iterdir() if d.is_dir()), key=lambda d: d.stat().st_mtime)
    return dirs[-1] if dirs else None


def hf_weight_files(folder: str | Path) -> tuple[list[Path], list[str]]:
    """(present files that make up the model, names of missing required files) for a HF folder."""
    folder = Path(folder)
    present: list[Path] = []
    missing: list[str] = []
    for name in HF_CONFIG_FILES:
        if (folder / name).is_file():
            present.append(folder / name)
        else:
            missing.append(name)
    weights = [folder / n for n in HF_WEIGHT_FILES if (folder / n).is_file()]
    if weights:
        present.append(weights[0])
    else:
        index = next((folder / n for n in HF_INDEX_FILES if (folder / n).is_file()), None)
        if index is None:
            missing.append(HF_WEIGHT_FILES[0])
        else:
            try:
                shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            except (OSError, json.JSONDecodeError, KeyError, AttributeError) as e:
                raise MissingWeightsError(f"{index}: unreadable weight index ({e})") from e
            present.append(index)
            for s in shards:
                if (folder / s).is_file():
                    present.append(folder / s)
                else:
                    missing.append(s)
    return present, missing


def read_hf_config(folder: str | Path) -> dict:
    """``config.json`` of a Hugging Face model folder (to check ``model_type`` before loading)."""
    p = Path(folder) / "config.json"
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: unreadable model config ({e})") from e
    if not isinstance(d, dict):
        raise InputError(f"{p}: model config must be a JSON object")
    return d


def resolve_hf_weights(model: str, model_id: str, weights: str | Path | None) -> Path:
    """The local HF model folder for ``model`` (``--weights`` or the cache), checked complete.

    Raises :class:`MissingWeightsError` with one line naming the folder, the missing files and
    the model to download elsewhere. Touches only the file system (never the network).
    """
    hint = (f"download the Hugging Face model {model_id} on a connected machine "
            f"(`huggingface-cli download {model_id} --local-dir DIR`) and pass --weights DIR")
    if weights is None:
        snap = find_hf_snapshot(model_id)
        if snap is None:
            raise MissingWeightsError(
                f"{model}: no weights given and {model_id} is not in the Hugging Face cache "
                f"{hf_cache_dir()} (expected {', '.join(HF_CONFIG_FILES)}, {HF_WEIGHT_FILES[0]}); {hint}")
        folder = snap
    else:
        folder = Path(weights).expanduser()
        if not folder.is_dir():
            raise MissingWeightsError(
                f"{model}: weights folder {folder} does not exist (expected {', '.join(HF_CONFIG_FILES)}, "
                f"{HF_WEIGHT_FILES[0]} inside it); {hint}")
    _, missing = hf_weight_files(folder)
    if missing:
        raise MissingWeightsError(
            f"{model}: incomplete weights in {folder} (missing {', '.join(missing)}; expected "
            f"{', '.join(HF_CONFIG_FILES)}, {HF_WEIGHT_FILES[0]}); {hint}")
    return folder


def files_sha1(paths: list[Path], chunk: int = 1 << 22) -> str:
    """sha1 over (file name, full content) of ``paths`` in name order: the weights fingerprint."""
    h = hashlib.sha1()
    for p in sorted(Path(q) for q in paths):
        h.update(p.name.encode() + b"\0")
        with open(p, "rb") as f:
            while True:
                b = f.read(chunk)
                if not b:
                    break
                h.update(b)
    return h.hexdigest()


def resolve_metric3d(model: str, weights: str | Path | None, code_dir: str | Path | None,
                     checkpoint_name: str) -> tuple[Path, Path]:
    """(code folder with ``hubconf.py``, checkpoint file) for a Metric3D model, checked present.

    ``weights`` is the checkpoint file or a folder holding ``checkpoint_name`` (directly or in
    ``weights/``); ``code_dir`` defaults to the ``weights`` folder (a clone with the checkpoint in it).
    """
    hint = ("clone https://github.com/YvanYin/Metric3D and download "
            f"{checkpoint_name} (Hugging Face JUGGHM/Metric3D) on a connected machine")
    if weights is None:
        raise MissingWeightsError(
            f"{model}: pass --weights (the {checkpoint_name} file or a folder holding it) and --code "
            f"(the local Metric3D clone with hubconf.py); {hint}")
    w = Path(weights).expanduser()
    if w.is_file():
        ckpt = w
    else:
        cands = [w / checkpoint_name, w / "weights" / checkpoint_name]
        ckpt = next((c for c in cands if c.is_file()), None)
        if ckpt is None:
            raise MissingWeightsError(
                f"{model}: checkpoint {checkpoint_name} not found in {w} (looked for "
                f"{', '.join(str(c) for c in cands)}); {hint}")
    code = Path(code_dir).expanduser() if code_dir is not None else (w if w.is_dir() else w.parent)
    if not (code / "hubconf.py").is_file():
        raise MissingWeightsError(
            f"{model}: Metric3D code not found: {code / 'hubconf.py'} is missing (pass --code DIR, "
            f"the local Metric3D clone); {hint}")
    return code, ckpt
