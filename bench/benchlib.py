"""Pieces the tracking benches share (imported as a sibling module: the scripts run as
``python bench/<name>.py``, so their folder is first on ``sys.path``)."""
from __future__ import annotations

import numpy as np

from tomgs_recon.enhance.nuc import NUCConfig, apply_fixed_pattern, estimate_fixed_pattern
from tomgs_recon.tracking.tracking_image import tracking_images


def tracker_input(seq) -> tuple[list[np.ndarray], float]:
    """What ``tomgs track`` gives the tracker for a simulated sequence (the locally normalised
    NUC-corrected raw frames) and the length of its true path (for ATE in % of the path)."""
    raw = list(seq.raw)
    pattern, _ = estimate_fixed_pattern(raw, NUCConfig(), usable=~seq.frozen)
    local = tracking_images([apply_fixed_pattern(r, pattern) for r in raw])
    return local, float(np.linalg.norm(np.diff(seq.T_wc[:, :3, 3], axis=0), axis=1).sum())


def markdown_table(title: str, columns: list[str], rows: list[list[str]]) -> str:
    """A bench/RESULTS.md section: ``### title``, a blank line, the header, the rule, one line per row."""
    lines = [f"### {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])
