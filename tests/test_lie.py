"""SE(3)/Sim(3) Lie-group operations: exp/log round trips, adjoint identity, Jacobians vs finite differences."""
import torch

from tomgs_recon.geometry import lie

torch.manual_seed(0)


def _rand_xi(n, dim=6, scale=1.0):
    return (torch.randn(n, dim, dtype=torch.float64) * scale)


def test_so3_exp_log_roundtrip_including_small_and_near_pi():
    w = torch.cat([_rand_xi(50, 3), 1e-7 * _rand_xi(5, 3)])
    axis = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
    w = torch.cat([w.renorm(2, 0, 3.0), axis * (torch.pi - 1e-5)])
    R = lie.so3_exp(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-10)
    assert torch.allclose(lie.so3_exp(lie.so3_log(R)), R, atol=1e-8)


def test_se3_exp_log_inverse_and_adjoint():
    xi = _rand_xi(32)
    T = lie.se3_exp(xi)
    assert torch.allclose(lie.se3_exp(lie.se3_log(T)), T, atol=1e-9)
    assert torch.allclose(lie.se3_inv(T) @ T, torch.eye(4, dtype=torch.float64).expand_as(T), atol=1e-10)
    eta = _rand_xi(32, scale=0.3)
    lhs = T @ lie.se3_exp(eta) @ lie.se3_inv(T)
    rhs = lie.se3_exp((lie.se3_adjoint(T) @ eta[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-9)


def test_se3_act_jacobian_matches_finite_differences():
    T = lie.se3_exp(_rand_xi(4))
    X = torch.randn(4, 3, dtype=torch.float64)
    Xh = torch.cat([X, torch.rand(4, 1, dtype=torch.float64) + 0.1], -1)
    for P in (X, Xh):
        Y = lie.se3_act(T, P)
        J = lie.se3_act_jacobian(Y)
        h = 1e-6
        for k in range(6):
            d = torch.zeros(4, 6, dtype=torch.float64)
            d[:, k] = h
            num = (lie.se3_act(lie.se3_exp(d) @ T, P) - lie.se3_act(lie.se3_exp(-d) @ T, P)) / (2 * h)
            assert torch.allclose(num, J[..., k], atol=1e-7)


def test_so3_left_jacobian_inverse_and_fd():
    w = _rand_xi(8, 3)
    J = lie.so3_left_jacobian(w)
    assert torch.allclose(J @ lie.so3_left_jacobian_inv(w), torch.eye(3, dtype=torch.float64).expand_as(J), atol=1e-9)
    # exp(w + dw) ~= exp(J_l dw) exp(w)
    dw = 1e-6 * torch.randn(8, 3, dtype=torch.float64)
    lhs = lie.so3_exp(w + dw)
    rhs = lie.so3_exp((J @ dw[..., None])[..., 0]) @ lie.so3_exp(w)
    assert torch.allclose(lhs, rhs, atol=1e-11)


def test_sim3_exp_log_adjoint_action():
    xi = _rand_xi(16, 7, 0.7)
    T = lie.sim3_exp(xi)
    assert torch.allclose(lie.sim3_log(T), xi, atol=1e-8)
    s = torch.linalg.det(T[:, :3, :3]) ** (1 / 3)
    assert torch.allclose(s, torch.exp(xi[:, 6]), atol=1e-10)
    assert torch.allclose(lie.sim3_inv(T) @ T, torch.eye(4, dtype=torch.float64).expand_as(T), atol=1e-9)
    eta = _rand_xi(16, 7, 0.2)
    lhs = T @ lie.sim3_exp(eta) @ lie.sim3_inv(T)
    rhs = lie.sim3_exp((lie.sim3_adjoint(T) @ eta[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-8)
    X = torch.randn(16, 3, dtype=torch.float64)
    Y = lie.sim3_act(T, X)
    J = lie.sim3_act_jacobian(Y)
    h = 1e-6
    for k in range(7):
        d = torch.zeros(16, 7, dtype=torch.float64)
        d[:, k] = h
        num = (lie.sim3_act(lie.sim3_exp(d) @ T, X) - lie.sim3_act(lie.sim3_exp(-d) @ T, X)) / (2 * h)
        assert torch.allclose(num, J[..., k], atol=1e-6)


def test_se3_interpolate_endpoints_and_midpoint():
    T0 = lie.se3_exp(_rand_xi(3))
    T1 = lie.se3_exp(_rand_xi(3))
    a = torch.tensor([0.0, 1.0, 0.5], dtype=torch.float64)
    Ti = lie.se3_interpolate(T0, T1, a)
    assert torch.allclose(Ti[0], T0[0], atol=1e-9) and torch.allclose(Ti[1], T1[1], atol=1e-9)
    mid = lie.se3_interpolate(Ti[2:3], T1[2:3], torch.tensor([1.0], dtype=torch.float64))
    assert torch.allclose(mid, T1[2:3], atol=1e-9)


def test_float32_batched_shapes():
    xi = torch.randn(2, 5, 6)
    T = lie.se3_exp(xi)
    assert T.shape == (2, 5, 4, 4) and T.dtype == torch.float32
    assert lie.se3_log(T).shape == (2, 5, 6)
