"""Depth-prior backends: the protocol, the model registry and the array helpers they share.

A backend turns a batch of enhanced 8-bit frames at working resolution into one float32 map per
frame at the same resolution::

    backend = build_backend("depth-anything-v2-small", weights="DIR", device="cpu")
    maps = backend.predict(batch_u8)          # [B, H, W] uint8 -> [B, H, W] float32
    backend.info.kind, backend.info.metric    # "disparity", False

``kind`` says whether values are z-depth or disparity (inverse depth), ``metric`` whether they are
in metres (ZoeDepth, Metric3D, DA-V2 metric fine-tunes) or only relative (affine-invariant
disparity of Depth Anything V2). The odometry fuses priors as disparity with a per-frame
scale/shift (``theta * D_mono + gamma``, GlORIE-SLAM DSPO; docs/odometry.md §3.2-3.3), so
relative disparity is enough; :func:`to_disparity` converts depth priors.

Backends load weights only from local folders; nothing here ever contacts a model hub.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import cv2
import numpy as np

from tomgs_recon.errors import InputError


@dataclass
class BackendInfo:
    """What a loaded backend produces (recorded in ``WS/priors/meta.json``)."""

    model: str
    """registry name, e.g. 'depth-anything-v2-small'"""
    kind: str
    """'depth' | 'disparity'"""
    metric: bool
    """metres (True) or relative (False)"""
    model_id: str = ""
    """upstream model id / checkpoint name"""
    model_type: str = ""
    """e.g. transformers config.model_type"""
    weights: str = ""
    """local folder / file the weights came from"""
    weights_sha1: str = ""
    """sha1 over the weight + config files"""
    input_size: tuple[int, int] | None = None
    """network input (h, w); set by the first predict()"""
    extra: dict = field(default_factory=dict)


@dataclass
class LocalWeights:
    """Weights a stage runner found and read (``tomgs_formats.priors`` / ``.weights``) for a backend.

    ``path``: the Hugging Face model folder or the checkpoint file; ``sha1`` over the weight files;
    ``config``: the folder's parsed config.json (HF); ``code``: the local Metric3D clone;
    ``state``: the checkpoint's tensors, already loaded with ``weights_only=True`` (Metric3D).
    """

    path: Path
    sha1: str = ""
    config: dict = field(default_factory=dict)
    code: Path | None = None
    state: dict | None = None


@runtime_checkable
class DepthBackend(Protocol):
    """``predict(batch_u8 [B, H, W] uint8) -> [B, H, W] float32`` at the input resolution."""

    info: BackendInfo

    def predict(self, batch_u8: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ModelSpec:
    """A registered model name: family (backend module), upstream id and a one-line description."""

    name: str
    family: str
    """'hf' | 'metric3d'"""
    model_id: str
    """HF repo id, or Metric3D hub entry point"""
    description: str
    checkpoint: str = ""
    """Metric3D checkpoint file name"""
    input_size: tuple[int, int] | None = None
    """Metric3D network input (h, w)"""


MODELS: dict[str, ModelSpec] = {}
ALIASES: dict[str, str] = {}
_FAMILIES: dict[str, Callable[..., DepthBackend]] = {}


def register_model(spec: ModelSpec, *aliases: str) -> None:
    MODELS[spec.name] = spec
    for a in aliases:
        ALIASES[a] = spec.name


def register_family(family: str, builder: Callable[..., DepthBackend]) -> None:
    """``builder(spec, weights, device, **opts) -> DepthBackend`` for every model of ``family``."""
    _FAMILIES[family] = builder


def resolve_model(name: str) -> ModelSpec:
    key = ALIASES.get(name, name)
    if key not in MODELS:
        raise InputError(f"--model {name!r}: unknown model (choose from {', '.join(model_choices())})")
    return MODELS[key]


def model_choices() -> list[str]:
    """Every accepted ``--model`` value (besides ``none`` and ``external``)."""
    return sorted(set(MODELS) | set(ALIASES))


def build_backend(name: str, weights: LocalWeights, device: str = "cpu", **opts) -> DepthBackend:
    """Build the backend for model ``name`` (see :data:`MODELS`) from resolved local ``weights``."""
    spec = resolve_model(name)
    if spec.family not in _FAMILIES:      # lazy: importing transformers costs seconds
        if spec.family == "hf":
            from tomgs_recon.depth import hf  # noqa: F401  (registers itself)
        elif spec.family == "metric3d":
            from tomgs_recon.depth import metric3d  # noqa: F401
    return _FAMILIES[spec.family](spec, weights=weights, device=device, **opts)


def check_device(device: str) -> str:
    """Validate ``--device``; CUDA must actually be usable (this project installs CPU torch)."""
    import torch

    if device == "cpu":
        return device
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise InputError(f"--device {device}: CUDA is not available in this torch build "
                             f"({torch.__version__}); use --device cpu")
        return device
    raise InputError(f"--device {device!r}: expected cpu or cuda")


# ------------------------------------------------------------------------------------------
# Registry of known models
# ------------------------------------------------------------------------------------------
for _size in ("Small", "Base", "Large"):
    register_model(ModelSpec(
        f"depth-anything-v2-{_size.lower()}", "hf", f"depth-anything/Depth-Anything-V2-{_size}-hf",
        f"Depth Anything V2 {_size} (relative disparity)"),
        *(("depth-anything-v2",) if _size == "Small" else ()))
register_model(ModelSpec("zoedepth-nyu-kitti", "hf", "Intel/zoedepth-nyu-kitti",
                         "ZoeDepth NYU+KITTI (metric depth)"), "zoedepth")
register_model(ModelSpec("zoedepth-nyu", "hf", "Intel/zoedepth-nyu", "ZoeDepth NYU (metric depth, indoor)"))
register_model(ModelSpec("zoedepth-kitti", "hf", "Intel/zoedepth-kitti", "ZoeDepth KITTI (metric depth, outdoor)"))
# Metric3D hub entry points, checkpoint names and network input sizes (YvanYin/Metric3D hubconf.py)
register_model(ModelSpec("metric3d-vit-small", "metric3d", "metric3d_vit_small", "Metric3D v2 ViT-S (metric depth)",
                         "metric_depth_vit_small_800k.pth", (616, 1064)), "metric3d")
register_model(ModelSpec("metric3d-vit-large", "metric3d", "metric3d_vit_large", "Metric3D v2 ViT-L (metric depth)",
                         "metric_depth_vit_large_800k.pth", (616, 1064)))
register_model(ModelSpec("metric3d-vit-giant2", "metric3d", "metric3d_vit_giant2", "Metric3D v2 ViT-g2 (metric depth)",
                         "metric_depth_vit_giant2_800k.pth", (616, 1064)))
register_model(ModelSpec("metric3d-convnext-large", "metric3d", "metric3d_convnext_large",
                         "Metric3D v1 ConvNeXt-L (metric depth)",
                         "convlarge_hourglass_0.3_150_step750k_v1.1.pth", (544, 1216)))


# ------------------------------------------------------------------------------------------
# Array helpers (pure)
# ------------------------------------------------------------------------------------------
def gray_to_rgb(batch_u8: np.ndarray) -> np.ndarray:
    """[B, H, W] uint8 -> [B, H, W, 3] uint8, gray replicated (how the thermal forks feed RGB nets)."""
    b = np.asarray(batch_u8)
    if b.ndim != 3 or b.dtype != np.uint8:
        raise InputError(f"depth backend input must be [B, H, W] uint8, got {b.dtype} {b.shape}")
    return np.repeat(b[..., None], 3, axis=-1)


def clean_map(arr: np.ndarray) -> tuple[np.ndarray, int]:
    """(map with non-finite and negative values set to 0 = invalid, number of such pixels)."""
    a = np.asarray(arr, dtype=np.float32)
    bad = ~np.isfinite(a) | (a < 0)
    n = int(bad.sum())
    if n:
        a = np.where(bad, np.float32(0), a)
    return a, n


def resize_map(arr: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize a float map to ``width`` x ``height`` without smearing invalid (0) pixels.

    Normalised interpolation: values and the validity mask are resized alike and divided, so a
    valid pixel never mixes with zeros; output pixels with < 50 % valid support become 0.
    Area averaging when shrinking, bilinear when enlarging (pixel-centre convention of OpenCV).
    """
    a = np.asarray(arr, dtype=np.float32)
    if a.shape == (height, width):
        return a.copy()
    interp = cv2.INTER_AREA if (width < a.shape[1] and height < a.shape[0]) else cv2.INTER_LINEAR
    valid = (a > 0).astype(np.float32)
    if valid.all():
        return cv2.resize(a, (width, height), interpolation=interp)
    num = cv2.resize(a * valid, (width, height), interpolation=interp)
    den = cv2.resize(valid, (width, height), interpolation=interp)
    out = np.where(den >= 0.5, num / np.maximum(den, 1e-12), 0.0).astype(np.float32)
    return out


def _invert(m: np.ndarray) -> np.ndarray:
    out = np.zeros_like(m)
    np.divide(1.0, m, out=out, where=m > 0)
    return out


def to_disparity(maps: np.ndarray, kind: str) -> np.ndarray:
    """Disparity ``1/z`` from depth priors (0 stays 0 = invalid); disparity priors pass through."""
    m = np.asarray(maps, dtype=np.float32)
    if kind not in ("depth", "disparity"):
        raise InputError(f"prior kind must be 'depth' or 'disparity', got {kind!r}")
    return m if kind == "disparity" else _invert(m)


def to_depth(maps: np.ndarray, kind: str) -> np.ndarray:
    """z-depth from disparity priors (0 stays 0 = invalid); depth priors pass through."""
    m = np.asarray(maps, dtype=np.float32)
    if kind not in ("depth", "disparity"):
        raise InputError(f"prior kind must be 'depth' or 'disparity', got {kind!r}")
    return m if kind == "depth" else _invert(m)
