"""Bounded tracking memory (tracking/flow_operator.py, frontend.py): per edge the flow operator keeps
its grid-sized start, target and weight, not the full-resolution flow; full flows, blurs and
gradients are bounded caches whose evicted entries are recomputed to the same values, so a run
with tiny caches gives the trajectory of a run that keeps everything; the frontend forgets the
images of keyframes the graph removed."""
import numpy as np
import pytest

import tomgs_recon.tracking.tio as tio
from tomgs_recon.tracking.flow_operator import FlowOperator, FlowOperatorConfig
from tomgs_recon.tracking.tio import TrackerConfig, track_sequence


@pytest.fixture(scope="module")
def seq():
    from tomgs_recon.enhance import enhance_sequence
    from tomgs_recon.simulate import SimConfig, simulate_sequence
    s = simulate_sequence(SimConfig(frames=40, width=160, height=128, motion="aggressive", seed=0))
    return s, np.stack(enhance_sequence(list(s.raw)))


def _track(seq, flow_cfg: FlowOperatorConfig, monkeypatch):
    """Track ``seq`` with its own operator; (result, operator, graph, frontend)."""
    s, imgs = seq
    got = {}
    run_frontend = tio._run_frontend

    def capture(graph, *a, **k):
        got["graph"] = graph
        got["fe"] = run_frontend(graph, *a, **k)
        return got["fe"]

    monkeypatch.setattr(tio, "_run_frontend", capture)
    op = FlowOperator(flow_cfg)
    res = track_sequence(imgs, s.camera, s.timestamps, s.frozen, s.prior_disp, None, TrackerConfig(), op)
    return res, op, got["graph"], got["fe"]


def test_bounded_caches_give_the_trajectory_of_unbounded_ones(seq, monkeypatch):
    everything = FlowOperatorConfig(flow_cache_mb=1e9, batch_edges=10 ** 9, frame_cache=10 ** 9)
    ref, ref_op, _, _ = _track(seq, everything, monkeypatch)
    assert ref_op.flow_recomputed == 0
    tight = FlowOperatorConfig(flow_cache_mb=0.0, batch_edges=2, frame_cache=2)
    got, op, graph, fe = _track(seq, tight, monkeypatch)
    assert op.flow_recomputed > 0                  # evicted reverse flows were needed and rebuilt
    assert op.flow_calls == ref_op.flow_calls      # the same edges re-estimated at the same updates
    assert np.array_equal(got.T_cw, ref.T_cw)
    assert np.array_equal(got.keyframes, ref.keyframes)
    assert np.array_equal(got.kf_depth, ref.kf_depth) and np.array_equal(got.kf_valid, ref.kf_valid)

    # per edge: start (h, w, 2) + target (h, w, 2) + weight (h, w), float32 -- not the (H, W, 2)
    # flow, 3.2x more at any size (H W = 64 h w)
    H, W = seq[1].shape[1:]
    h, w = H // 8, W // 8
    mem = op.memory()
    assert len(op.cache) > 0 and mem["edges"] <= len(op.cache) * 20 * h * w
    assert mem["flows"] == 0                       # the budget: none kept between updates
    assert len(op._conf_in) <= 2
    assert mem["frames"] <= len(op.images) * 2 * H * W
    assert mem["frame_cache"] <= 2 * 8 * H * W
    # the unbounded run kept a full flow per cached edge
    assert ref_op.memory()["flows"] >= len(ref_op.cache) * H * W * 8 // 2

    # the frontend keeps images only for keyframes still in the graph, although some were removed
    assert graph._next_slot > graph.K
    assert set(fe.images) <= set(graph.slots) and set(fe._feats) <= set(graph.slots)
