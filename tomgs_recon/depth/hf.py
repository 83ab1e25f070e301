"""Depth Anything V2 and ZoeDepth through ``transformers``, loaded strictly offline.

Weights come from a local folder (``--weights DIR``) or an already-populated Hugging Face cache
snapshot (see :mod:`tomgs_formats.priors` for the layout); ``HF_HUB_OFFLINE=1`` and
``local_files_only=True`` are always in force, so no hub is ever contacted. A missing or incomplete
folder fails before ``transformers`` is even imported (a few milliseconds).

Input: the enhanced gray frame replicated to 3 channels, then the model's **own** image processor
(``preprocessor_config.json``: resize rule, ``ensure_multiple_of``, mean/std, padding). Output:
``predicted_depth`` mapped back to the working resolution (padding removed, bilinear sampling at
working pixel centres). What the values mean is read from ``config.json``:

=================================  ========================  =========
``model_type`` (+ estimation type)  values                    metric
=================================  ========================  =========
``depth_anything`` relative        disparity (affine-inv.)   no
``depth_anything`` metric          depth [m]                 yes
``zoedepth``                       depth [m]                 yes
``dpt``                            disparity (relative)      no
=================================  ========================  =========
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tomgs_recon.depth.base import BackendInfo, LocalWeights, ModelSpec, check_device, gray_to_rgb, register_family
from tomgs_recon.errors import InputError, TomgsError

# ZoeDepth pads each side with reflection by int(sqrt(size / 2) * 3) px before resizing
# (transformers ZoeDepthImageProcessor.pad_image / post_process_depth_estimation docstring).
ZOE_PAD_FACTOR = 3.0


def force_offline() -> None:
    """Make every Hugging Face code path refuse network access in this process."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    try:  # the hub library reads the variable at import; patch it if it was imported earlier
        import huggingface_hub.constants as hc

        hc.HF_HUB_OFFLINE = True
    except Exception:  # pragma: no cover - hub library absent or changed
        pass


def prior_kind_of(model_type: str, depth_estimation_type: str | None, where: str = "config.json") -> tuple[str, bool]:
    """(kind, metric) of a transformers depth model from its config (see the module table)."""
    if model_type == "depth_anything":
        if (depth_estimation_type or "relative") == "metric":
            return "depth", True
        return "disparity", False
    if model_type == "zoedepth":
        return "depth", True
    if model_type == "dpt":
        return "disparity", False
    raise InputError(f"{where}: unsupported depth model_type {model_type!r} "
                     "(expected depth_anything, zoedepth or dpt)")


def zoe_padding(height: int, width: int) -> tuple[int, int]:
    """Reflection padding (rows, cols) ZoeDepth's processor adds around a ``height`` x ``width`` image."""
    return int(np.sqrt(height / 2) * ZOE_PAD_FACTOR), int(np.sqrt(width / 2) * ZOE_PAD_FACTOR)


def sample_to_frame(pred, box: tuple[float, float, float, float], height: int, width: int):
    """Bilinearly sample network output ``pred`` [B, h, w] at the working pixel centres.

    ``box = (y0, y1, x0, x1)`` is where the frame lies inside the network's canvas, as fractions
    of the output (0..1; the rest is padding). Pixel (u, v) of the ``width`` x ``height`` frame maps
    to canvas fraction x0 + (u + 0.5) / width * (x1 - x0) (pixel-centre convention).
    """
    import torch
    import torch.nn.functional as F

    y0, y1, x0, x1 = box
    dev, dt = pred.device, pred.dtype
    gx = 2 * (x0 + (torch.arange(width, device=dev, dtype=dt) + 0.5) / width * (x1 - x0)) - 1
    gy = 2 * (y0 + (torch.arange(height, device=dev, dtype=dt) + 0.5) / height * (y1 - y0)) - 1
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)      # (H, W, [x, y])
    grid = grid.unsqueeze(0).expand(pred.shape[0], -1, -1, -1)
    out = F.grid_sample(pred.unsqueeze(1), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, 0].clamp_min(0)


class HFDepthBackend:
    """A transformers ``AutoModelForDepthEstimation`` + ``AutoImageProcessor`` on local files."""

    def __init__(self, spec: ModelSpec, weights: LocalWeights, device: str = "cpu",
                 input_size: int | None = None, **_ignored) -> None:
        folder = Path(weights.path)
        self._check_family(spec, str(weights.config.get("model_type", "")), folder)   # before any import
        self.device = check_device(device)
        force_offline()
        try:
            import transformers
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        except ImportError as e:
            raise TomgsError(f"{spec.name}: needs the optional package transformers "
                             f"(pip install -e '.[depth]'; {e})") from e

        transformers.utils.logging.set_verbosity_error()
        transformers.utils.logging.disable_progress_bar()
        try:
            self.processor = AutoImageProcessor.from_pretrained(str(folder), local_files_only=True)
            # weights_only (the default in transformers 5) keeps a pickled .bin from running code
            self.model = AutoModelForDepthEstimation.from_pretrained(str(folder), local_files_only=True,
                                                                     weights_only=True)
        except Exception as e:  # transformers raises many types on a bad folder; a pickle it refuses too
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"{folder}: cannot load {spec.name} ({type(e).__name__}: {msg[:200]})") from e
        self.model.to(self.device).eval()
        cfg = self.model.config
        model_type = getattr(cfg, "model_type", "")
        self._check_family(spec, model_type, folder)
        kind, metric = prior_kind_of(model_type, getattr(cfg, "depth_estimation_type", None),
                                     str(folder / "config.json"))
        self._zoe = model_type == "zoedepth"
        self._overrides: dict = {}
        if input_size is not None:
            if int(input_size) < 14:
                raise InputError(f"--input-size {input_size}: too small")
            self._overrides["size"] = {"height": int(input_size), "width": int(input_size)}
        self.info = BackendInfo(model=spec.name, kind=kind, metric=metric, model_id=spec.model_id,
                                model_type=model_type, weights=str(folder), weights_sha1=weights.sha1)
        self._box_cache: dict = {}

    @staticmethod
    def _check_family(spec: ModelSpec, model_type: str, folder: Path) -> None:
        want = "zoedepth" if spec.name.startswith("zoedepth") else "depth_anything"
        ok = model_type == want or (want == "depth_anything" and model_type == "dpt")
        if not ok:
            raise InputError(f"{folder / 'config.json'}: model_type {model_type!r} does not match "
                             f"--model {spec.name} (expected {want})")

    def _frame_box(self, rgb0: np.ndarray, pixel_hw: tuple[int, int]) -> tuple[float, float, float, float]:
        """Where the frame lies in the network input, as fractions (padding excluded)."""
        h, w = rgb0.shape[:2]
        key = (h, w, pixel_hw)
        if key in self._box_cache:
            return self._box_cache[key]
        box = (0.0, 1.0, 0.0, 1.0)
        if getattr(self.processor, "do_pad", False):
            if self._zoe:
                ph, pw = zoe_padding(h, w)
                box = (ph / (h + 2 * ph), (ph + h) / (h + 2 * ph), pw / (w + 2 * pw), (pw + w) / (w + 2 * pw))
            else:   # DPT: centre padding to a multiple of size_divisor after the resize
                hp, wp = pixel_hw
                hr, wr = self.processor(images=[rgb0], return_tensors="pt", do_pad=False,
                                        **self._overrides)["pixel_values"].shape[-2:]
                top, left = (hp - hr) // 2, (wp - wr) // 2
                box = (top / hp, (top + hr) / hp, left / wp, (left + wr) / wp)
        self._box_cache[key] = box
        return box

    def predict(self, batch_u8: np.ndarray) -> np.ndarray:
        import torch

        rgb = gray_to_rgb(batch_u8)
        _, h, w = batch_u8.shape
        inputs = self.processor(images=list(rgb), return_tensors="pt", **self._overrides)
        pv = inputs["pixel_values"].to(self.device)
        box = self._frame_box(rgb[0], tuple(pv.shape[-2:]))
        with torch.inference_mode():
            pred = self.model(pixel_values=pv).predicted_depth
            if pred.ndim == 4:
                pred = pred[:, 0]
            out = sample_to_frame(pred.float(), box, h, w)
        if self.info.input_size is None:
            self.info.input_size = (int(pv.shape[-2]), int(pv.shape[-1]))
        return out.cpu().numpy().astype(np.float32)


def _build(spec: ModelSpec, weights: LocalWeights, device: str = "cpu", **opts) -> HFDepthBackend:
    return HFDepthBackend(spec, weights=weights, device=device, **opts)


register_family("hf", _build)
