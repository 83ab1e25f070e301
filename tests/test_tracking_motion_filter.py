"""The motion filter follows fast forward motion: driving at 6 m/s along the simulated corridor,
the flow to the keyframe grows by ~25 px per frame at the image border, beyond what DIS follows
from the previous frame's flow alone; the extrapolated start keeps the measured motion growing
with the real one, so keyframes come every few frames instead of every 5-30."""
import numpy as np

from tomgs_recon.simulate import SimConfig, simulate_sequence
from tomgs_recon.tracking.flow_operator import FlowOperator, FlowOperatorConfig
from tomgs_recon.tracking.tracking_image import tracking_images


def _measured(seq, local, extrapolate: bool) -> list[float]:
    op = FlowOperator(FlowOperatorConfig(motion_extrapolate=extrapolate))
    op.add_frames([0], local[0][None], None)
    return [op.frame_motion(0, local[b]) for b in range(1, len(local))]


def test_motion_filter_follows_forward_driving():
    seq = simulate_sequence(SimConfig(frames=5, width=320, height=256, seed=0, scene="corridor", motion="drive"))
    local = tracking_images(list(seq.raw))
    ext = _measured(seq, local, True)
    # the real mean flow of frames 1-4 from frame 0 is 1.4, 3.0, 5.1, 8.0 grid px
    assert all(b > a for a, b in zip(ext, ext[1:])), ext
    assert ext[3] > 2.5 * ext[0], ext                        # 3.1x when written
    chained = _measured(seq, local, False)
    assert ext[0] == chained[0]                              # the first frame has nothing to extrapolate
    assert ext[3] > 1.4 * chained[3], (ext, chained)         # 1.55 vs 0.92 grid px when written


def test_driving_with_an_object_moving_along_tracks_in_one_component():
    """Forward driving at 6 m/s with a warm box moving with the camera ~2 m ahead (frames 6-18 of
    24): every frame tracked in one component, no restart, and the box's cells rejected by the
    rigidity weights (graph updates). With the motion filter's chained start alone, 11 of the 24
    frames were lost and the run failed."""
    from tomgs_recon.evaluation.ate import ate
    from tomgs_recon.tracking.tio import TrackerConfig, camera_to_world, track_sequence
    seq = simulate_sequence(SimConfig(frames=24, width=320, height=256, seed=0, scene="corridor", motion="drive",
                                      moving_object=True))
    local = tracking_images(list(seq.raw))
    res = track_sequence(local, seq.camera, seq.timestamps, seq.frozen, None, None, TrackerConfig())
    assert res.figures["restarts"] == [] and res.figures["components"] == 1
    assert (res.frame_component == 0).all()
    path = float(np.linalg.norm(np.diff(seq.T_wc[:, :3, 3], axis=0), axis=1).sum())
    err = ate(camera_to_world(res.T_cw)[:, :3, 3], seq.T_wc[:, :3, 3]).rmse
    assert err < 0.03 * path, 100 * err / path               # 2.6 % when written (3.3 % with Huber alone)
