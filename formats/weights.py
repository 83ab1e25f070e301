"""Local model weight files: where they are looked up and how they are read (never executed).

* :func:`read_state_dict`: ``torch.load(weights_only=True)`` and nothing else: tensors and plain
  containers load, a pickle that needs more (code) is refused with one line naming the file.
* LPIPS (AlexNet variant, v0.1) needs two files that are never downloaded:

  - the AlexNet backbone, torchvision's ``alexnet-owt-7be5be79.pth`` (keys ``features.{0,3,6,8,10}.
    {weight,bias}``), looked up in ``$TOMGS_LPIPS_DIR``, then ``$TORCH_HOME/hub/checkpoints``
    (default ``~/.cache/torch/hub/checkpoints``);
  - the linear heads, the lpips package's ``weights/v0.1/alex.pth`` (keys
    ``lin{0..4}.model.1.weight``), looked up in ``$TOMGS_LPIPS_DIR`` (as ``alex.pth``) or inside an
    installed ``lpips`` package (found without importing it: importing lpips needs torchvision).

Depth-network weights (Hugging Face folders, Metric3D checkpoints) are resolved in
:mod:`tomgs_formats.priors`.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from tomgs_recon.errors import InputError

LPIPS_BACKBONE_FILE = "alexnet-owt-7be5be79.pth"
LPIPS_LINEAR_FILE = "alex.pth"


def read_state_dict(path: str | Path, what: str = "weights") -> dict:
    """The tensors of a torch checkpoint (``weights_only=True``); :class:`InputError` otherwise."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {what} file not found")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # a corrupt file, or a pickle that would need code to load
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(f"{p}: {what} not loadable as plain tensors ({type(e).__name__}: {first[:160]}); "
                         "tomgs loads weights with torch.load(weights_only=True) only") from None
    if not isinstance(state, dict):
        raise InputError(f"{p}: {what} is a {type(state).__name__}, not a state dict")
    return state


def lpips_backbone_candidates() -> list[Path]:
    out = []
    if os.environ.get("TOMGS_LPIPS_DIR"):
        out.append(Path(os.environ["TOMGS_LPIPS_DIR"]) / LPIPS_BACKBONE_FILE)
    torch_home = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch"))
    out.append(torch_home / "hub" / "checkpoints" / LPIPS_BACKBONE_FILE)
    return out


def lpips_linear_candidates() -> list[Path]:
    out = []
    if os.environ.get("TOMGS_LPIPS_DIR"):
        out.append(Path(os.environ["TOMGS_LPIPS_DIR"]) / LPIPS_LINEAR_FILE)
    try:
        spec = importlib.util.find_spec("lpips")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            out.append(Path(loc) / "weights" / "v0.1" / LPIPS_LINEAR_FILE)
    return out


def find_lpips_weights() -> tuple[Path | None, Path | None, str]:
    """(backbone file, linear file, reason) — the reason says what is missing when one is None."""
    bb = next((p for p in lpips_backbone_candidates() if p.is_file()), None)
    ln = next((p for p in lpips_linear_candidates() if p.is_file()), None)
    if bb is None:
        return None, ln, (f"AlexNet backbone {LPIPS_BACKBONE_FILE} not found (looked in: "
                          + ", ".join(str(p.parent) for p in lpips_backbone_candidates()) + ")")
    if ln is None:
        return bb, None, ("LPIPS v0.1 linear weights alex.pth not found (set TOMGS_LPIPS_DIR or install "
                          "the lpips package's weights)")
    return bb, ln, ""
