"""Resumable-state checkpoints in a format that cannot carry code (``WS/map/checkpoint.npz``).

A checkpoint is one ``.npz`` file (read with ``allow_pickle=False``): every array or tensor of the
state is one member, and the nesting (dicts with str/int keys, lists, tuples, numbers, strings,
None) is a JSON document stored as the member ``__tree__``. Loading rebuilds the same structure
with tensors as CPU ``torch.Tensor`` and arrays as ``numpy.ndarray``; nothing in the file is
executed, so a crafted checkpoint in a shared workspace can at worst be rejected as malformed.
"""
from __future__ import annotations

import io
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from tomgs_formats.workspace import atomic_file
from tomgs_recon.errors import InputError

_TREE = "__tree__"


def _encode(obj: Any, arrays: dict[str, np.ndarray]) -> Any:
    import torch

    if isinstance(obj, torch.Tensor):
        key = f"a{len(arrays)}"
        arrays[key] = obj.detach().cpu().numpy()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = obj
        return {"__ndarray__": key}
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else {"__float__": repr(obj)}
    if isinstance(obj, dict):
        items = []
        for k, v in obj.items():
            if not isinstance(k, (str, int)) or isinstance(k, bool):
                raise TypeError(f"checkpoint keys must be str or int, got {type(k).__name__}")
            items.append([k, _encode(v, arrays)])
        return {"__dict__": items}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, arrays) for v in obj]
    raise TypeError(f"cannot store a {type(obj).__name__} in a checkpoint")


def _decode(node: Any, arrays, where: str) -> Any:
    import torch

    if isinstance(node, list):
        return [_decode(v, arrays, where) for v in node]
    if not isinstance(node, dict):
        return node
    if "__tensor__" in node or "__ndarray__" in node:
        key = node.get("__tensor__", node.get("__ndarray__"))
        if key not in arrays.files:
            raise InputError(f"{where}: malformed checkpoint (missing array {key!r})")
        arr = arrays[key]
        return torch.from_numpy(np.array(arr)) if "__tensor__" in node else np.array(arr)
    if "__float__" in node:
        return float(node["__float__"])
    if "__tuple__" in node:
        return tuple(_decode(v, arrays, where) for v in node["__tuple__"])
    if "__dict__" in node:
        return {k: _decode(v, arrays, where) for k, v in node["__dict__"]}
    raise InputError(f"{where}: malformed checkpoint (unknown node {sorted(node)[:3]})")


def save_checkpoint(path: str | Path, state: Any) -> None:
    """Write ``state`` (nested dicts/lists of tensors, arrays and plain values) atomically."""
    arrays: dict[str, np.ndarray] = {}
    tree = _encode(state, arrays)
    arrays[_TREE] = np.frombuffer(json.dumps(tree).encode(), dtype=np.uint8)
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def load_checkpoint(path: str | Path) -> Any:
    """Read a checkpoint written by :func:`save_checkpoint`; :class:`InputError` if malformed."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as arrays:
            if _TREE not in arrays.files:
                raise InputError(f"{path}: not a tomgs checkpoint (no {_TREE})")
            tree = json.loads(bytes(arrays[_TREE]).decode())
            return _decode(tree, arrays, str(path))
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, UnicodeDecodeError,
            io.UnsupportedOperation, RecursionError) as e:
        raise InputError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from None
