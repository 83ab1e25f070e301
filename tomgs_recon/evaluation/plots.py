"""Evaluation figures rendered to uint8 BGR arrays (the stage runner writes them as PNG)."""
from __future__ import annotations

import numpy as np


def _fig_to_bgr(fig) -> np.ndarray:
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    import matplotlib.pyplot as plt

    plt.close(fig)
    return np.ascontiguousarray(rgba[:, :, [2, 1, 0]])


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _top_axes(ref: np.ndarray, est: np.ndarray) -> tuple[int, int]:
    """The two axes with the largest extent of the reference path (a 'top view')."""
    ext = np.ptp(np.concatenate([ref, est]), axis=0)
    a, b = np.argsort(ext)[::-1][:2]
    return int(min(a, b)), int(max(a, b))


def trajectory_top_view(est_aligned: np.ndarray, ref: np.ndarray | None, title: str = "") -> np.ndarray:
    """Top view of the (aligned) estimated trajectory against ground truth."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    r = ref if ref is not None else est_aligned
    a, b = _top_axes(r, est_aligned)
    names = "xyz"
    if ref is not None:
        ax.plot(ref[:, a], ref[:, b], "k--", lw=1.5, label="ground truth")
    ax.plot(est_aligned[:, a], est_aligned[:, b], "-", color="tab:red", lw=1.5, label="tomgs (aligned)")
    ax.plot(est_aligned[:1, a], est_aligned[:1, b], "o", color="tab:green", label="start")
    ax.set_xlabel(names[a]); ax.set_ylabel(names[b]); ax.axis("equal"); ax.grid(alpha=0.3)
    ax.legend(loc="best"); ax.set_title(title or "trajectory (top view)")
    fig.tight_layout()
    return _fig_to_bgr(fig)


def error_over_time(t: np.ndarray, err: np.ndarray, title: str = "ATE over time") -> np.ndarray:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3), dpi=100)
    ax.plot(t - t[0], err, lw=1.2)
    ax.set_xlabel("time [s]"); ax.set_ylabel("translation error"); ax.grid(alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    return _fig_to_bgr(fig)


def loss_curve(steps: np.ndarray, losses: dict[str, np.ndarray], title: str = "training loss",
               marker: float | None = None, marker_label: str = "") -> np.ndarray:
    """Log-scale loss curves over iterations, with an optional vertical marker (e.g. where the
    mapper's refinement starts)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.8), dpi=100)
    for name, v in losses.items():
        v = np.asarray(v, float)
        if v.size:
            ax.plot(steps, np.maximum(v, 1e-8), lw=0.8, label=name)
    if marker is not None:
        ax.axvline(marker, color="k", ls="--", lw=0.8, label=marker_label or None)
    ax.set_xlabel("iteration"); ax.set_yscale("log"); ax.grid(alpha=0.3); ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    return _fig_to_bgr(fig)


def contact_sheet(rows: list[list[np.ndarray]], labels: list[str] | None = None, pad: int = 2) -> np.ndarray:
    """Grid of equally sized gray uint8 tiles (each row e.g. render / enhanced / |error|)."""
    import cv2

    if not rows:
        return np.zeros((8, 8, 3), np.uint8)
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    H = len(rows) * (h + pad) + pad + (18 if labels else 0)
    W = ncol * (w + pad) + pad
    sheet = np.full((H, W, 3), 40, np.uint8)
    y0 = 18 if labels else 0
    if labels:
        for c, lab in enumerate(labels[:ncol]):
            cv2.putText(sheet, lab, (pad + c * (w + pad) + 2, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (230, 230, 230), 1, cv2.LINE_AA)
    for r, row in enumerate(rows):
        for c, tile in enumerate(row):
            t = tile if tile.ndim == 3 else cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR)
            y = y0 + pad + r * (h + pad)
            x = pad + c * (w + pad)
            sheet[y:y + h, x:x + w] = t[:h, :w]
    return sheet


def false_colour_preview(image: np.ndarray, vmin: float, vmax: float, cmap: str = "inferno",
                         label: str = "counts", title: str = "") -> np.ndarray:
    """A radiometric image (counts or kelvin) in a false-colour map with a colour bar legend
    (matplotlib colormaps; ``ironbow`` is this project's palette from mapping/radiometry)."""
    from matplotlib.colors import ListedColormap

    from tomgs_recon.mapping.radiometry import colormap

    plt = _plt()
    h, w = image.shape
    cm = ListedColormap(colormap(np.linspace(0, 1, 256), cmap)) if cmap in ("ironbow", "gray") else cmap
    fig, ax = plt.subplots(figsize=(max(w / 100, 2.0) + 1.2, max(h / 100, 1.5)), dpi=100)
    im = ax.imshow(image, cmap=cm, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)
    bar = fig.colorbar(im, ax=ax, fraction=0.05, pad=0.02)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _fig_to_bgr(fig)
