"""Optimiser surgery for densification: row edits of the Gaussian tensors and their Adam moments.

The shapes follow gsplat's strategy protocol:

* ``params`` maps names to per-Gaussian tensors (one row per Gaussian), edited in place (its
  entries are replaced). Entries an optimiser holds are replaced together with their Adam
  moments; the others (bookkeeping such as ``kf_id``) are only re-indexed.
* ``optimizers`` maps names to the ``torch.optim.Adam`` holding that tensor: one optimiser per
  name (gsplat) or one optimiser with a parameter group per name (the mapper). The group is found
  by the identity of its tensor or by its ``"name"``.
* ``state`` (optional) holds the strategy's statistics: every tensor in it with one row per
  Gaussian follows the edit; new rows start at zero.

Surviving rows keep their Adam moments (``exp_avg``, ``exp_avg_sq``) and step count; new rows
start from zero moments, so a clone or a split child is not pushed by its parent's momentum.
"""
from __future__ import annotations

from typing import Callable

import torch

from tomgs_recon.mapping.raster import quat_to_rotmat

Params = dict[str, torch.Tensor]
Optimizers = dict[str, torch.optim.Optimizer]


def _n_rows(params: Params) -> int:
    return int(next(iter(params.values())).shape[0]) if params else 0


def groups_of(opt: torch.optim.Optimizer | None, name: str, tensor: torch.Tensor) -> list[dict]:
    """The parameter groups of ``opt`` that hold ``tensor``: found by identity or by ``"name"``."""
    if opt is None:
        return []
    return [g for g in opt.param_groups if g["params"][0] is tensor or g.get("name") == name]


def _edit(params: Params, optimizers: Optimizers, state: dict | None,
          rows: Callable[[torch.Tensor], torch.Tensor], new: Params | None) -> None:
    """Replace every row tensor ``t`` by ``cat(rows(t), new)`` (moments and stats: zero rows for ``new``)."""
    n = _n_rows(params)
    n_add = 0 if new is None else _n_rows(new)

    def extend(t: torch.Tensor, extra: torch.Tensor | None) -> torch.Tensor:
        parts = [rows(t)]
        if n_add:
            parts.append(torch.zeros((n_add,) + t.shape[1:], dtype=t.dtype, device=t.device)
                         if extra is None else extra.detach().to(device=t.device, dtype=t.dtype))
        return torch.cat(parts)

    for name, old in list(params.items()):
        fresh = extend(old.detach(), None if new is None else new[name]).requires_grad_(old.requires_grad)
        opt = optimizers.get(name)
        for group in groups_of(opt, name, old):
            held = group["params"][0]
            fresh.requires_grad_(True)
            st = opt.state.pop(held, None)
            if st:
                for key in ("exp_avg", "exp_avg_sq"):
                    if key in st:
                        st[key] = extend(st[key], None)
                opt.state[fresh] = st
            group["params"][0] = fresh
        params[name] = fresh
    if state is not None:
        for key, v in list(state.items()):
            if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == n:
                state[key] = extend(v, None)


def _on(mask: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return mask.bool().to(t.device)


def select_rows(params: Params, optimizers: Optimizers, keep: torch.Tensor, state: dict | None = None) -> None:
    """Keep the rows where ``keep`` (bool [N]) is true."""
    _edit(params, optimizers, state, lambda t: t[_on(keep, t)], None)


def remove_rows(params: Params, optimizers: Optimizers, mask: torch.Tensor, state: dict | None = None) -> int:
    """Remove the rows where ``mask`` (bool [N]) is true; returns how many (nothing is edited for 0)."""
    n = int(mask.sum())
    if n:
        select_rows(params, optimizers, ~mask.bool(), state)
    return n


def append_rows(params: Params, optimizers: Optimizers, new: Params, state: dict | None = None) -> int:
    """Append ``new`` (same names as ``params``) with zero Adam moments and zero statistics."""
    n_add = _n_rows(new)
    if n_add:
        _edit(params, optimizers, state, lambda t: t, new)
    return n_add


def duplicate_rows(params: Params, optimizers: Optimizers, mask: torch.Tensor, state: dict | None = None) -> int:
    """Append exact copies of the rows where ``mask`` is true (3DGS clone); returns how many."""
    idx = torch.nonzero(mask.bool()).squeeze(1)
    new = {k: v.detach().cpu()[idx].clone() for k, v in params.items()}
    return append_rows(params, optimizers, new, state)


def split_rows(params: Params, optimizers: Optimizers, mask: torch.Tensor, n_split: int, scale_div: float,
               generator: torch.Generator | None = None, state: dict | None = None) -> int:
    """Replace each row where ``mask`` is true by ``n_split`` samples from its Gaussian (3DGS split).

    The samples' means are drawn from N(mean, R diag(s^2) R^T) (``means``, ``quats``,
    ``log_scales``), their scales are the parent's divided by ``scale_div``; every other entry
    is copied from the parent. The parents are removed and the children appended at the end.
    Returns the number of parents split.
    """
    idx = torch.nonzero(mask.bool()).squeeze(1)
    if idx.numel() == 0:
        return 0
    p = {k: v.detach().cpu()[idx] for k, v in params.items()}
    s = torch.exp(p["log_scales"]).repeat(n_split, 1)
    R = quat_to_rotmat(p["quats"]).repeat(n_split, 1, 1)
    eps = torch.randn(s.shape, generator=generator) * s
    new = {k: v.repeat((n_split,) + (1,) * (v.dim() - 1)) for k, v in p.items()}
    new["means"] = (R @ eps[..., None])[..., 0] + p["means"].repeat(n_split, 1)
    new["log_scales"] = torch.log(s / scale_div)
    _edit(params, optimizers, state, lambda t: t[_on(~mask.bool(), t)], new)
    return int(idx.numel())
