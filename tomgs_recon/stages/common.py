"""Artifact loading shared by the output stages (render, mesh, export): map, poses, frame sets."""
from __future__ import annotations

import numpy as np
import torch

from tomgs_formats import trajectory as traj_io
from tomgs_formats.frames import read_frames
from tomgs_formats.keyframes import read_keyframes
from tomgs_formats.mapdocs import read_map_frames
from tomgs_formats.splat_ply import read_splat_ply
from tomgs_formats.workspace import Workspace
from tomgs_recon.errors import MissingArtifactError
from tomgs_recon.geometry.camera import invert_pose
from tomgs_recon.mapping.gaussians import activated_arrays


def load_splats(ws: Workspace, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Activated Gaussian parameters from ``WS/map/splats.ply`` as float32 tensors."""
    if not ws.splats_ply.exists():
        raise MissingArtifactError(f"{ws.splats_ply}: missing (run `tomgs map` first)")
    return activated_arrays(read_splat_ply(ws.splats_ply), device)

HELDOUT_EVERY = 5  # held-out protocol (MonoGS eval): every 5th frame is a test view, never a mapping view


def is_heldout(index: int, every: int = HELDOUT_EVERY) -> bool:
    """True for the frames the map never trains on and render/eval score (every ``every``-th; 0 = none)."""
    return every > 0 and index % every == 0


def load_trajectory(ws: Workspace) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps [N], T_cw [N,4,4]) of every frame from ``WS/tracking/trajectory.txt``.

    A trajectory that poses only some frames (SfM leaves unregistered frames out) is matched to
    ``frames.json`` by timestamp (1 ms); the frames it lacks get NaN poses."""
    if not ws.trajectory_txt.exists():
        raise MissingArtifactError(f"{ws.trajectory_txt}: missing (run `tomgs track` first)")
    t, T_wc = traj_io.read_tum(ws.trajectory_txt)
    T_cw = invert_pose(T_wc)
    if not ws.frames_json.exists():
        return t, T_cw
    ts = np.array([f.timestamp for f in read_frames(ws)])
    if len(ts) == len(t) and np.allclose(ts, t, atol=1e-3):
        return t, T_cw
    j = np.abs(t[None, :] - ts[:, None]).argmin(axis=1)
    out = np.full((len(ts), 4, 4), np.nan)
    ok = np.abs(t[j] - ts) < 1e-3
    out[ok] = T_cw[j[ok]]
    return ts, out


def keyframe_indices(ws: Workspace) -> list[int]:
    """Frame indices of the tracker's keyframes (``WS/tracking/keyframes.json``)."""
    return read_keyframes(ws).indices


def mapping_frame_indices(ws: Workspace) -> list[int]:
    """Frames the mapper trained on (``WS/map/frames.json`` when present, else tracking keyframes)."""
    doc = read_map_frames(ws)
    return doc.frames if doc is not None else keyframe_indices(ws)


def heldout_indices(ws: Workspace, every: int = 5) -> list[int]:
    """The paper's (MonoGS) protocol: every ``every``-th frame that is not a mapping frame.

    Frozen (flat-field) frames are excluded: they repeat an earlier image; dropout (dead) frames too,
    and frames without a pose (not registered by SfM). The map stage never trains on these frames
    (:func:`is_heldout`), so a held-out set remains whatever the keyframe rule.
    """
    frames = read_frames(ws)
    used = set(mapping_frame_indices(ws))
    posed = np.isfinite(load_trajectory(ws)[1]).all(axis=(1, 2)) if ws.trajectory_txt.exists() else None
    return [f.index for f in frames if f.index % every == 0 and f.index not in used and not f.no_info
            and (posed is None or posed[f.index])]
