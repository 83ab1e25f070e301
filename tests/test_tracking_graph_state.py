"""FactorGraph owns its state: a snapshot restores every keyframe and edge store (and the
operator forgets keyframes added since), rescaling keeps the reprojections, and replacing the
edges keeps the old ones as active edges next to the new pairs."""
import numpy as np
import torch

from tomgs_recon.tracking.graph import FactorGraph
from tomgs_recon.tracking.operator import UpdateOperator, UpdateOut
from tomgs_recon.tracking.projective import projective_transform

H, W = 4, 5
INTR = torch.tensor([4.0, 4.0, 2.0, 1.5], dtype=torch.float64)


class RecordingOperator(UpdateOperator):
    name = "recording"

    def __init__(self):
        self.frames: set[int] = set()

    def add_frames(self, ids, images_u8, mask=None):
        self.frames.update(ids)

    def remove_frames(self, ids):
        self.frames.difference_update(ids)

    def step(self, ii, jj, coords1):
        return UpdateOut(coords1.clone(), torch.ones_like(coords1))


def _pose(x):
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = x
    return T


def _graph(n=3, prior=False):
    g = FactorGraph(RecordingOperator(), INTR, H, W)
    img = np.zeros((8 * H, 8 * W), np.uint8)
    for k in range(n):
        p = torch.full((H, W), 0.5 + k, dtype=torch.float64) if prior else None
        g.add_keyframe(k, img, _pose(0.1 * k), torch.full((H, W), 1.0 + k, dtype=torch.float64), p)
    g.add_edges([(0, 1), (1, 0), (1, 2), (2, 1)])
    return g


def _fields(g):
    return dict(slots=list(g.slots), frames=list(g.frames), poses=g.poses.clone(), disps=g.disps.clone(),
                prior=g.prior.clone(), theta=g.theta.clone(), gamma=g.gamma.clone(), good=g.dso_good.clone(),
                edges=list(g.edges), inactive=dict(g.inactive), age=dict(g.age), last=dict(g.last_meas),
                op=set(g.op.frames))


def _same(a, b):
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert torch.equal(a[k], b[k]) or (torch.isnan(a[k]).all() and torch.isnan(b[k]).all()), k
        else:
            assert a[k] == b[k], k


def test_restore_returns_to_the_snapshot_twice():
    g = _graph(prior=True)
    g.operator_step()
    g.retire_edges(1)
    before = _fields(g)
    state = g.snapshot()
    for _ in range(2):          # one snapshot serves several failed tries
        g.add_keyframe(7, np.zeros((8 * H, 8 * W), np.uint8), _pose(1.0), torch.ones(H, W), torch.ones(H, W))
        g.add_edges([(2, 3), (3, 2)])
        g.disps[0] += 1.0       # in-place edits must not reach the snapshot
        g.poses[1, 0, 3] = 5.0
        g.operator_step()
        new = g.slots[-1]       # slot ids are never reused
        assert g.K == 4 and new in g.op.frames
        g.restore(state)
        _same(before, _fields(g))
        assert new not in g.op.frames


def test_rescale_keeps_reprojections():
    g = _graph()
    ii, jj = g.edge_positions(g.edges)
    c0, _ = projective_transform(g.poses, g.disps, g.intr, ii, jj)
    g.theta = torch.ones(g.K, dtype=torch.float64)
    g.gamma = torch.full((g.K,), 2.0, dtype=torch.float64)
    poses = g.poses
    g.rescale(4.0)
    c1, _ = projective_transform(g.poses, g.disps, g.intr, ii, jj)
    assert torch.allclose(c0, c1, atol=1e-12)
    assert torch.allclose(g.disps[1], torch.full((H, W), 0.5, dtype=torch.float64))
    assert torch.allclose(g.theta, torch.full((g.K,), 0.25, dtype=torch.float64))
    assert torch.allclose(g.gamma, torch.full((g.K,), 0.5, dtype=torch.float64))
    assert float(poses[1, 0, 3]) == 0.1     # the old pose tensor is not changed in place


def test_replace_edges_keeps_old_edges_active():
    g = _graph(4)
    g.add_edges([(2, 3), (3, 2)])
    g.operator_step()
    g.retire_edges(2)           # (0,1), (1,0), (1,2), (2,1) become inactive
    g.replace_edges([(0, 3), (3, 0)])
    assert not g.inactive
    assert g.edges[:2] == [(g.slots[0], g.slots[3]), (g.slots[3], g.slots[0])]
    assert set(g.edges) == {(0, 3), (3, 0), (0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    assert all(g.age[e] == 0 for e in g.edges)


def test_move_segment_scales_only_the_segment():
    g = _graph(prior=True)
    g.theta = torch.ones(g.K, dtype=torch.float64)
    g.gamma = torch.ones(g.K, dtype=torch.float64)
    state = g.snapshot()
    new = torch.stack([_pose(3.0), _pose(4.0)])
    g.move_segment(1, new, 2.0)
    assert torch.equal(g.poses[0], state.poses[0]) and torch.equal(g.poses[1:], new)
    assert torch.equal(g.disps[0], state.disps[0]) and torch.equal(g.disps[1:], state.disps[1:] / 2.0)
    assert g.theta.tolist() == [1.0, 0.5, 0.5] and g.gamma.tolist() == [1.0, 0.5, 0.5]
    g.set_disparity(2, torch.zeros(H, W, dtype=torch.float32))
    assert g.disps.dtype == torch.float64 and float(g.disps[2].abs().sum()) == 0.0
    assert torch.equal(state.disps[2], torch.full((H, W), 3.0, dtype=torch.float64))


def test_only_the_graph_writes_its_state():
    """No other tracking module assigns to a graph's keyframe or edge state (``g.poses = ...``,
    ``graph.disps[k] = ...``, ``g.poses[:, :3, 3] *= s``): they call FactorGraph methods."""
    import ast
    from pathlib import Path
    state = {"slots", "frames", "poses", "disps", "prior", "theta", "gamma", "dso_good", "dso_fit",
             "dso_off", "edges", "inactive", "last_meas", "age"}
    folder = Path(__file__).resolve().parents[1] / "tomgs_recon" / "tracking"

    def writes(node):
        while isinstance(node, (ast.Subscript, ast.Tuple)):
            if isinstance(node, ast.Tuple):
                return any(writes(e) for e in node.elts)
            node = node.value
        return (isinstance(node, ast.Attribute) and node.attr in state and isinstance(node.value, ast.Name)
                and node.value.id in ("g", "graph"))

    bad = []
    for p in sorted(folder.glob("*.py")):
        if p.name == "graph.py":
            continue
        for n in ast.walk(ast.parse(p.read_text())):
            targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(n, ast.AugAssign) else []
            bad += [f"{p.name}:{n.lineno}" for t in targets if writes(t)]
    assert not bad
