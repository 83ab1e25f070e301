"""8-bit inputs through `tomgs enhance`: what the flow tracker sees does not depend on the enhance
method, and a per-frame AGC gain/offset (0.8-1.2, +-20 gray levels) flags no frame frozen."""
import shutil

import numpy as np
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.frames import FrameRecord, read_frames, write_camera, write_frames
from tomgs_formats.images import write_png
from tomgs_formats.workspace import Workspace
from tomgs_recon.geometry.camera import PinholeCamera
from tomgs_recon.simulate.sequence import SimConfig, simulate_sequence
from tomgs_recon.stages.track import TrackConfig, tracking_frames


def _ws_8bit(root, frames8, times):
    ws = Workspace(root)
    recs = []
    for i, f in enumerate(frames8):
        write_png(ws.raw_frame(i), f)
        recs.append(FrameRecord(i, f"{i:06d}.png", float(times[i]), f"src/{i}.png", []))
    write_frames(ws, recs)
    h, w = frames8[0].shape
    write_camera(ws, PinholeCamera(0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2, w, h))
    return ws


def test_enhance_method_does_not_change_what_the_tracker_sees_on_agc_frames(tmp_path):
    s = simulate_sequence(SimConfig(frames=24, width=160, height=128, motion="smooth", seed=1))
    raw = s.raw.astype(np.float32)
    lo, hi = np.percentile(raw, (1, 99))
    f8 = np.clip((raw - lo) * 255 / (hi - lo), 0, 255)
    rng = np.random.default_rng(7)
    g, o = rng.uniform(0.8, 1.2, len(f8)), rng.uniform(-20, 20, len(f8))
    jumped = np.clip(np.rint(f8 * g[:, None, None] + o[:, None, None]), 0, 255).astype(np.uint8)
    assert np.abs(np.diff(jumped.reshape(len(f8), -1).mean(1))).max() > 8   # brightness really jumps
    base = _ws_8bit(tmp_path / "a", list(jumped), s.timestamps)
    other = Workspace(tmp_path / "b")
    shutil.copytree(base.root, other.root)
    runner = CliRunner()
    seen = []
    for ws, method in ((base, "fieldscale"), (other, "fixed")):
        res = runner.invoke(app, ["enhance", str(ws.root), "--method", method])
        assert res.exit_code == 0, res.output
        frames = read_frames(ws)
        assert not any(f.no_info for f in frames), [(f.index, f.flags) for f in frames if f.flags]
        seen.append(np.asarray(tracking_frames(ws, frames, TrackConfig(), None, jumped[0].shape)))
    assert np.array_equal(seen[0], seen[1])
    # ... and it ignores the jumps: the same frames without them give nearly the same images
    plain = _ws_8bit(tmp_path / "c", list(f8.round().astype(np.uint8)), s.timestamps)
    ref = np.asarray(tracking_frames(plain, read_frames(plain), TrackConfig(), None, jumped[0].shape))
    unclipped = (f8 * g[:, None, None] + o[:, None, None] > 2) & (f8 * g[:, None, None] + o[:, None, None] < 253)
    diff = np.abs(seen[0].astype(np.int16) - ref.astype(np.int16))
    # measured 2.4 gray levels (the 8-bit quantisation at another gain); the jumps are ~20
    assert diff[unclipped].mean() < 4, diff[unclipped].mean()
