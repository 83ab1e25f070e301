"""Trajectory filler: the acceleration prior is zero on constant body velocity and its
linearisation matches finite differences; a smoothed step with no data puts the frames between
two fixed keyframes on the constant-velocity path; chunks never split a keyframe interval."""
import numpy as np
import torch

from tomgs_recon.geometry.lie import se3_exp, se3_inv, se3_log
from tomgs_recon.tracking.filler import _chunks, _triples, acceleration_prior, smoothed_step


def _constant_velocity(n, v, T0=None):
    T0 = torch.eye(4, dtype=torch.float64) if T0 is None else T0
    return torch.stack([se3_exp(torch.as_tensor(v, dtype=torch.float64) * k) @ T0 for k in range(n)])


V = [0.01, -0.02, 0.03, 0.004, -0.006, 0.003]    # translation, rotation per frame


def test_acceleration_prior_zero_on_constant_velocity_and_not_otherwise():
    T = _constant_velocity(6, V)
    ts = np.arange(6) / 30.0
    tri = np.stack([np.arange(4), np.arange(1, 5), np.arange(2, 6)], 1)
    r0, coef = acceleration_prior(T, ts, tri, 1 / 30.0)
    assert r0.abs().max() < 1e-12
    assert torch.allclose(coef, torch.tensor([1.0, -2.0, 1.0], dtype=torch.float64).expand(4, 3))
    # non-uniform timestamps with the same velocity per second: still zero
    ts2 = np.array([0.0, 0.02, 0.07, 0.08, 0.12, 0.2])
    T2 = torch.stack([se3_exp(torch.as_tensor(V, dtype=torch.float64) * 30 * t) for t in ts2])
    r2, _ = acceleration_prior(T2, ts2, tri, 1 / 30.0)
    assert r2.abs().max() < 1e-12
    # an accelerating frame is penalised
    T3 = T.clone()
    T3[3] = se3_exp(torch.tensor([0.005, 0, 0, 0, 0, 0], dtype=torch.float64)) @ T3[3]
    r3, _ = acceleration_prior(T3, ts, tri, 1 / 30.0)
    assert r3.abs().max() > 4e-3


def test_acceleration_prior_linearisation_matches_finite_differences():
    T = _constant_velocity(3, V)
    T[2] = se3_exp(torch.tensor([0.002, 0.001, -0.003, 0.001, 0.0, 0.002], dtype=torch.float64)) @ T[2]
    ts = np.array([0.0, 1 / 30, 2 / 30])
    tri = np.array([[0, 1, 2]])
    r0, coef = acceleration_prior(T, ts, tri, 1 / 30.0)
    eps = 1e-6
    for node in range(3):
        for k in range(6):
            x = torch.zeros(6, dtype=torch.float64)
            x[k] = eps
            Tp = T.clone()
            Tp[node] = se3_exp(x) @ Tp[node]
            rp, _ = acceleration_prior(Tp, ts, tri, 1 / 30.0)
            num = (rp - r0)[0] / eps
            ana = torch.zeros(6, dtype=torch.float64)
            ana[k] = coef[0, node]
            # exact up to the adjoint of the inter-frame motion (taken as identity): O(|V|)
            assert (num - ana).abs().max() < 0.05, (node, k, num, ana)


def test_smoothed_step_without_data_recovers_constant_velocity_between_keyframes():
    n = 9
    truth = _constant_velocity(n, V)
    rng = np.random.default_rng(0)
    T = truth.clone()
    frames = np.arange(1, n - 1)
    for f in frames:
        T[f] = se3_exp(torch.as_tensor(rng.normal(0, 0.01, 6))) @ truth[f]
    free = np.zeros(n, bool)
    free[frames] = True
    known = ~free
    Hf = torch.eye(6, dtype=torch.float64).expand(len(frames), 6, 6).clone() * 1e-8
    gf = torch.zeros(len(frames), 6, dtype=torch.float64)
    ts = np.arange(n) / 30.0
    for _ in range(5):
        dx = smoothed_step(Hf, gf, T, frames, free, known, ts, 1 / 30.0, weight=1e8, lm=0.0, ep=0.0)
        assert dx is not None
        T[frames] = se3_exp(dx) @ T[frames]
    err = se3_log(T @ se3_inv(truth)).abs().max()
    assert err < 1e-6, err


def test_smoothed_step_balances_data_against_the_prior():
    """With a strong data term each frame goes to its measurement; with weight 0 nothing couples."""
    n = 5
    truth = _constant_velocity(n, V)
    frames = np.arange(1, n - 1)
    free = np.zeros(n, bool)
    free[frames] = True
    meas = se3_exp(torch.tensor([0.003, 0, 0, 0, 0, 0], dtype=torch.float64))   # measured offset
    gf = se3_log(meas)[None].repeat(len(frames), 1)          # data optimum: exp(offset) T
    Hf = torch.eye(6, dtype=torch.float64).expand(len(frames), 6, 6).clone()
    dx0 = smoothed_step(Hf, gf, truth.clone(), frames, free, ~free, np.arange(n) / 30.0, 1 / 30.0,
                        weight=0.0, lm=0.0, ep=0.0)
    assert torch.allclose(dx0, gf)
    dx1 = smoothed_step(Hf, gf, truth.clone(), frames, free, ~free, np.arange(n) / 30.0, 1 / 30.0,
                        weight=10.0, lm=0.0, ep=0.0)
    assert (dx1[:, 0] > 0).all() and (dx1[:, 0] < 0.5 * 0.003).all()


def test_triples_stop_at_frames_that_are_neither_free_nor_known():
    free = np.array([0, 1, 1, 0, 1, 1, 0, 0], bool)
    known = np.array([1, 0, 0, 1, 0, 0, 0, 1], bool)     # frame 6: no information / later chunk
    tri = _triples(free, known)
    assert tri.tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]]


def test_chunks_hold_whole_keyframe_intervals():
    k0 = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])          # keyframe before each todo frame
    todo = list(range(10))
    ch = _chunks(todo, k0, 4)
    assert ch == [[0, 1, 2, 3, 4], [5, 6, 7, 8], [9]]
    for c in ch[:-1]:
        assert k0[c[-1]] != k0[c[-1] + 1]
