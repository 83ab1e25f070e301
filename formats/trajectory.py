"""Trajectory files: TUM, KITTI (N x 12) and EuRoC / vicon2gt CSV.

* **TUM** ``t tx ty tz qx qy qz qw`` per line, seconds, camera-to-world (``T_wc``); ``#`` comments.
* **KITTI** ``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz`` per line (3x4 row-major ``T_wc``),
  index-aligned with the frames, no timestamps (VIVID ``poses_thermal.txt``).
* **EuRoC / vicon2gt CSV**: comma separated, optional ``#``/text header, ``t[ns], px, py, pz,
  qw, qx, qy, qz, ...`` (w-first quaternion; further columns such as velocity and biases ignored).

All readers return 4x4 ``T_wc`` stacks (float64); quaternions are normalised on read. Every value
must be finite, quaternions non-zero and KITTI blocks rotations: an error names the line otherwise.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tomgs_formats.workspace import write_text_atomic
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import matrix_to_quat_wxyz, quat_wxyz_to_matrix

GT_FORMATS = ("tum", "kitti", "euroc")


def _pose_stack(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _check_poses(T_wc: np.ndarray, where: str) -> np.ndarray:
    T = np.asarray(T_wc, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{where}: poses must be (N, 4, 4), got {T.shape}")
    return T


def _load_rows(path: Path, delimiter: str | None, min_cols: int, name: str) -> np.ndarray:
    """Numeric rows of a text table, skipping blank, ``#`` and non-numeric header lines."""
    if not path.exists():
        raise InputError(f"{path}: {name} file not found")
    rows, lines = [], []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        parts = [p for p in (s.split(delimiter) if delimiter else s.replace(",", " ").split()) if p.strip()]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            if not rows:  # a text header line (EuRoC "timestamp,p_x,...")
                continue
            raise InputError(f"{path}:{lineno}: non-numeric {name} line {s[:60]!r}") from None
        if len(vals) < min_cols:
            raise InputError(f"{path}:{lineno}: {name} line has {len(vals)} values, expected {min_cols}")
        bad = [v for v in vals[:min_cols] if not math.isfinite(v)]
        if bad:
            raise InputError(f"{path}:{lineno}: {name} line holds a non-finite value ({bad[0]!r})")
        rows.append(vals[:min_cols])
        lines.append(lineno)
    if not rows:
        raise InputError(f"{path}: no {name} poses found")
    return np.asarray(rows, dtype=np.float64), lines


def _unit_quats(q_wxyz: np.ndarray, lines: list[int], path: Path) -> np.ndarray:
    """Quaternions normalised; a (near-)zero one is an error naming its line."""
    n = np.linalg.norm(q_wxyz, axis=1)
    bad = np.flatnonzero(~(n > 1e-6))
    if len(bad):
        raise InputError(f"{path}:{lines[bad[0]]}: quaternion {q_wxyz[bad[0]].tolist()} has zero length")
    return q_wxyz / n[:, None]


def _rotations(M: np.ndarray, lines: list[int], path: Path) -> np.ndarray:
    """KITTI rotation blocks, checked to be rotations (orthonormal within 1e-3, det +1)."""
    err = np.abs(np.einsum("nji,njk->nik", M, M) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(M)
    bad = np.flatnonzero(~((err < 1e-3) & (det > 0)))
    if len(bad):
        raise InputError(f"{path}:{lines[bad[0]]}: the 3x3 block is not a rotation "
                         f"(|R^T R - I| = {err[bad[0]]:.3g}, det {det[bad[0]]:.3g})")
    return M


# --- TUM ------------------------------------------------------------------------------------
def write_tum(path: str | Path, timestamps, T_wc) -> None:
    """Write a TUM trajectory (``t tx ty tz qx qy qz qw``, camera-to-world), atomically."""
    path = Path(path)
    T = _check_poses(T_wc, str(path))
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(t) != len(T):
        raise ValueError(f"{path}: {len(t)} timestamps for {len(T)} poses")
    q = matrix_to_quat_wxyz(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world), written by tomgs"]
    for i in range(len(T)):
        x, y, z = T[i, :3, 3]
        w, qx, qy, qz = q[i]
        lines.append(f"{t[i]:.9f} {x:.9g} {y:.9g} {z:.9g} {qx:.9g} {qy:.9g} {qz:.9g} {w:.9g}")
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t[N] seconds, T_wc[N,4,4]) from a TUM file."""
    path = Path(path)
    a, lines = _load_rows(path, None, 8, "TUM")
    q_wxyz = _unit_quats(a[:, [7, 4, 5, 6]], lines, path)
    return a[:, 0].copy(), _pose_stack(quat_wxyz_to_matrix(q_wxyz), a[:, 1:4])


# --- KITTI ----------------------------------------------------------------------------------
def write_kitti(path: str | Path, T_wc) -> None:
    """Write N x 12 KITTI poses (3x4 row-major camera-to-world), atomically."""
    path = Path(path)
    T = _check_poses(T_wc, str(path))
    lines = [" ".join(f"{v:.9g}" for v in T[i, :3, :4].reshape(-1)) for i in range(len(T))]
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_kitti(path: str | Path) -> np.ndarray:
    """T_wc[N,4,4] from an N x 12 KITTI file (index-aligned with the frames)."""
    path = Path(path)
    a, lines = _load_rows(path, None, 12, "KITTI")
    M = a.reshape(-1, 3, 4)
    return _pose_stack(_rotations(M[:, :, :3], lines, path), M[:, :, 3])


# --- EuRoC / vicon2gt -----------------------------------------------------------------------
def read_euroc(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t[N] seconds, T_wc[N,4,4]) from an EuRoC / vicon2gt CSV (ns timestamps, qw first)."""
    path = Path(path)
    a, lines = _load_rows(path, ",", 8, "EuRoC")
    t = a[:, 0] * 1e-9
    return t, _pose_stack(quat_wxyz_to_matrix(_unit_quats(a[:, 4:8], lines, path)), a[:, 1:4])


def write_euroc(path: str | Path, timestamps, T_wc) -> None:
    """Write an EuRoC-style CSV (``#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z``), atomically."""
    path = Path(path)
    T = _check_poses(T_wc, str(path))
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    q = matrix_to_quat_wxyz(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    for i in range(len(T)):
        vals = [*T[i, :3, 3], *q[i]]
        lines.append(f"{int(round(t[i] * 1e9))}," + ",".join(f"{v:.9g}" for v in vals))
    write_text_atomic(path, "\n".join(lines) + "\n")


# --- detection ------------------------------------------------------------------------------
def detect_gt_format(path: str | Path) -> str:
    """'tum' | 'kitti' | 'euroc' from the first data line (commas -> EuRoC, 12 values -> KITTI)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: ground-truth file not found")
    for line in path.read_text().splitlines():
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        if "," in s:
            return "euroc"
        n = len(s.split())
        if n == 12:
            return "kitti"
        if n == 8:
            return "tum"
        raise InputError(f"{path}: cannot tell the ground-truth format ({n} columns; expected TUM 8 or KITTI 12)")
    raise InputError(f"{path}: empty ground-truth file")


def read_groundtruth(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray | None, np.ndarray]:
    """(t[N] seconds or None for KITTI, T_wc[N,4,4]); ``fmt`` in 'auto', 'tum', 'kitti', 'euroc'."""
    fmt = (fmt or "auto").lower()
    if fmt == "auto":
        fmt = detect_gt_format(path)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        return None, read_kitti(path)
    if fmt in ("euroc", "vicon", "csv"):
        return read_euroc(path)
    raise InputError(f"{path}: unknown ground-truth format {fmt!r} (expected one of {', '.join(GT_FORMATS)})")
