"""Metric3D (v1 ConvNeXt / v2 ViT) from a local clone of its code and a local checkpoint.

Set-up on a machine with internet, then copy both folders over::

    git clone https://github.com/YvanYin/Metric3D            # code: hubconf.py, mono/
    # checkpoint from Hugging Face JUGGHM/Metric3D, e.g. metric_depth_vit_small_800k.pth
    pip install mmengine                 # Metric3D's code also imports it (not a tomgs dependency)
    tomgs depth WS --model metric3d-vit-small --weights metric_depth_vit_small_800k.pth --code Metric3D/

Loading is ``torch.hub.load(code_dir, entry, source="local", pretrain=False)`` (``pretrain=True``
would download), then the checkpoint's ``model_state_dict`` (read by the stage runner with
``torch.load(weights_only=True)``, :mod:`tomgs_formats.weights`) is loaded into it.

Inference follows the upstream recipe (``hubconf.py`` ``__main__``): keep-ratio resize so the frame
fits the network input (616 x 1064 ViT, 544 x 1216 ConvNeXt), constant padding with the mean
colour, ImageNet mean/std on the 0..255 scale, ``model.inference({"input": x})``, unpad, bilinear
upsampling to the working resolution, then the de-canonical transform with the *working*
intrinsics' focal length (:func:`decanonical_depth`) and a clamp to [0, 300] m.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tomgs_recon.depth.base import BackendInfo, LocalWeights, ModelSpec, check_device, gray_to_rgb, register_family
from tomgs_recon.errors import InputError, TomgsError

CANONICAL_FOCAL = 1000.0          # focal length [px] of Metric3D's canonical camera (upstream value)
MAX_DEPTH_M = 300.0               # upstream clamp of the metric output
PAD_RGB = (123.675, 116.28, 103.53)        # padding value = ImageNet mean on 0..255
MEAN_RGB = (123.675, 116.28, 103.53)
STD_RGB = (58.395, 57.12, 57.375)


def fit_scale(height: int, width: int, input_size: tuple[int, int]) -> float:
    """Keep-ratio resize factor so a ``height`` x ``width`` frame fits ``input_size`` (h, w)."""
    return min(input_size[0] / height, input_size[1] / width)


def metric3d_preprocess(rgb: np.ndarray, input_size: tuple[int, int]):
    """[B, H, W, 3] uint8 -> (normalised tensor [B, 3, h_in, w_in], pad (top, bottom, left, right), scale)."""
    import torch
    import torch.nn.functional as F

    b, h, w, _ = rgb.shape
    s = fit_scale(h, w, input_size)
    hr, wr = int(h * s), int(w * s)
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(hr, wr), mode="bilinear", align_corners=False)
    ph, pw = input_size[0] - hr, input_size[1] - wr
    pad = (ph // 2, ph - ph // 2, pw // 2, pw - pw // 2)
    canvas = torch.tensor(PAD_RGB, dtype=torch.float32).view(1, 3, 1, 1).repeat(b, 1, *input_size)
    canvas[:, :, pad[0]:pad[0] + hr, pad[2]:pad[2] + wr] = x
    mean = torch.tensor(MEAN_RGB).view(1, 3, 1, 1)
    std = torch.tensor(STD_RGB).view(1, 3, 1, 1)
    return (canvas - mean) / std, pad, s


def decanonical_depth(pred_canonical, fx_scaled: float, canonical_focal: float = CANONICAL_FOCAL):
    """Metric depth from canonical-camera depth: d = d_c * f / f_c (Metric3D, Yin et al. ICCV 2023,
    Sec. 3, canonical camera transformation; ``f`` is the focal length of the image the network saw)."""
    return pred_canonical * (fx_scaled / canonical_focal)


def metric3d_postprocess(pred, pad: tuple[int, int, int, int], height: int, width: int, fx: float, scale: float):
    """[B, 1|-, h_in, w_in] canonical depth -> [B, H, W] metres at the working resolution."""
    import torch.nn.functional as F

    if pred.ndim == 3:
        pred = pred[:, None]
    hin, win = pred.shape[-2:]
    pred = pred[:, :, pad[0]:hin - pad[1], pad[2]:win - pad[3]]
    pred = F.interpolate(pred.float(), size=(height, width), mode="bilinear", align_corners=False)[:, 0]
    return decanonical_depth(pred, fx * scale).clamp(0.0, MAX_DEPTH_M)


class Metric3DBackend:
    """Metric3D via ``torch.hub`` ``source="local"``; needs the working camera's focal length."""

    def __init__(self, spec: ModelSpec, weights: LocalWeights, device: str = "cpu",
                 fx: float | None = None, **_ignored) -> None:
        code, ckpt = Path(weights.code), Path(weights.path)
        if fx is None or not fx > 0:
            raise InputError(f"{spec.name}: needs the working focal length fx (camera.json), got {fx}")
        self.device = check_device(device)
        self.fx = float(fx)
        self.input_size = tuple(spec.input_size or (616, 1064))
        self.model = self._load(spec, code, ckpt, weights.state or {})
        self.info = BackendInfo(model=spec.name, kind="depth", metric=True, model_id=spec.model_id,
                                model_type="metric3d", weights=str(ckpt), weights_sha1=weights.sha1,
                                input_size=self.input_size, extra={"code": str(code), "fx": self.fx})

    def _load(self, spec: ModelSpec, code: Path, ckpt: Path, state: dict):
        import torch

        try:
            model = torch.hub.load(str(code), spec.model_id, source="local", pretrain=False)
        except ModuleNotFoundError as e:
            raise TomgsError(f"{code}: Metric3D's code needs the Python package {e.name!r} "
                             f"(install it; Metric3D also declares torchvision and mmengine)") from e
        except Exception as e:                               # missing hub deps, bad clone, ...
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise TomgsError(f"{code}: cannot build {spec.model_id} from the local Metric3D code "
                             f"({type(e).__name__}: {first})") from e
        sd = state.get("model_state_dict", state) if isinstance(state, dict) else state
        if not isinstance(sd, dict):
            raise InputError(f"{ckpt}: not a Metric3D checkpoint (no model_state_dict)")
        res = model.load_state_dict(sd, strict=False)
        n_model = len(model.state_dict())
        if n_model and len(res.missing_keys) > 0.1 * n_model:
            raise InputError(f"{ckpt}: checkpoint does not match {spec.model_id} "
                             f"({len(res.missing_keys)} of {n_model} parameters missing)")
        return model.to(self.device).eval()

    def predict(self, batch_u8: np.ndarray) -> np.ndarray:
        import torch

        rgb = gray_to_rgb(batch_u8)
        _, h, w = batch_u8.shape
        x, pad, s = metric3d_preprocess(rgb, self.input_size)
        with torch.inference_mode():
            out = self.model.inference({"input": x.to(self.device)})
            pred = out[0] if isinstance(out, (tuple, list)) else out
            depth = metric3d_postprocess(pred, pad, h, w, self.fx, s)
        return depth.cpu().numpy().astype(np.float32)


def _build(spec: ModelSpec, weights: LocalWeights, device: str = "cpu", **opts) -> Metric3DBackend:
    return Metric3DBackend(spec, weights=weights, device=device, **opts)


register_family("metric3d", _build)
