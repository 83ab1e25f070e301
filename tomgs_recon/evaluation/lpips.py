"""LPIPS (AlexNet variant, v0.1) implemented here, from local weights only.

The two weight files (torchvision's AlexNet backbone and the lpips package's v0.1 linear heads)
are found and read by :mod:`tomgs_formats.weights`; :func:`lpips_from_states` builds the model
from their state dicts. When either file is missing, LPIPS is reported as unavailable with the
reason (``tomgs eval``), never computed with random weights.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

_CHANNELS = (64, 192, 384, 256, 256)
# LPIPS ScalingLayer constants (inputs in [-1, 1])
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class AlexLPIPS(nn.Module):
    """AlexNet ``features`` trunk (5 ReLU taps) + 1x1 linear heads, LPIPS v0.1 formulation."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(inplace=False), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, 1, 2), nn.ReLU(inplace=False), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, 1, 1), nn.ReLU(inplace=False),
            nn.Conv2d(384, 256, 3, 1, 1), nn.ReLU(inplace=False),
            nn.Conv2d(256, 256, 3, 1, 1), nn.ReLU(inplace=False),
        )
        self.taps = (1, 4, 7, 9, 11)  # indices of the ReLU outputs used by LPIPS
        self.lins = nn.ModuleList([nn.Conv2d(c, 1, 1, bias=False) for c in _CHANNELS])
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))

    def _feats(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - self.shift) / self.scale
        out = []
        for k, layer in enumerate(self.features):
            x = layer(x)
            if k in self.taps:
                out.append(x)
        return out

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """LPIPS distance per batch item; ``a``, ``b`` are [B, 3, H, W] in [-1, 1]."""
        total = 0.0
        for lin, fa, fb in zip(self.lins, self._feats(a), self._feats(b)):
            na = fa / (fa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            nb = fb / (fb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((na - nb) ** 2).mean(dim=(2, 3))
        return total.view(-1)

    def load_weights(self, backbone: dict, linear: dict) -> None:
        feats = {k[len("features."):]: v for k, v in backbone.items() if k.startswith("features.")}
        self.features.load_state_dict(feats, strict=True)
        lin = {}
        for i in range(5):
            key = f"lin{i}.model.1.weight"
            if key not in linear:
                raise KeyError(f"LPIPS linear weights lack {key}")
            lin[f"{i}.weight"] = linear[key]
        self.lins.load_state_dict(lin, strict=True)


def lpips_from_states(backbone: dict, linear: dict, device: str = "cpu") -> AlexLPIPS:
    """The LPIPS model from the two state dicts (see :mod:`tomgs_formats.weights` for the files);
    raises ``KeyError``/``RuntimeError`` when they do not fit (never falls back to random weights)."""
    model = AlexLPIPS()
    model.load_weights(backbone, linear)
    return model.to(device).eval()


@torch.no_grad()
def lpips_distance(model: AlexLPIPS, img: np.ndarray, ref: np.ndarray) -> float:
    """LPIPS between two gray images in [0, 1] (gray repeated to 3 channels, mapped to [-1, 1])."""
    dev = next(model.parameters()).device

    def prep(x: np.ndarray) -> torch.Tensor:
        t = torch.as_tensor(np.clip(x, 0, 1), dtype=torch.float32, device=dev)
        return (t * 2 - 1).expand(1, 3, *t.shape)

    return float(model(prep(img), prep(ref))[0])
