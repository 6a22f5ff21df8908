import math

import torch

from lerobot_policy_tidal.flow_matching import (
    euler_integrate,
    flow_matching_loss,
    horizon_weights,
    interpolate,
    sample_flow_time,
)


def test_beta_time_concentrates_near_noise():
    torch.manual_seed(0)
    tau = sample_flow_time(100_000, mode="beta", alpha=5.0, beta=1.0)
    assert abs(tau.mean().item() - 1 / 6) < 0.01  # tau = 1 - u, E[u] = 5/6
    assert tau.min() >= 0 and tau.max() <= 1
    assert (tau < 0.5).float().mean() > 0.95  # P(tau < 0.5) = 1 - 0.5^5


def test_uniform_time_mean():
    torch.manual_seed(0)
    assert abs(sample_flow_time(100_000, mode="uniform").mean().item() - 0.5) < 0.01


def test_path_endpoints_noise_at_zero():
    x0, x1 = torch.randn(3, 16, 2), torch.randn(3, 16, 2)
    assert torch.equal(interpolate(x0, x1, torch.zeros(3)), x0)
    assert torch.equal(interpolate(x0, x1, torch.ones(3)), x1)


def test_loss_target_points_from_noise_to_data():
    # Asymmetric endpoints (x1 - x0 > 0 everywhere, no symmetry between them): a reversed target cannot score
    # 0.
    x0 = torch.arange(48, dtype=torch.float32).view(2, 8, 3) / 10 - 1.0  # noise side, tau = 0
    x1 = torch.linspace(2.0, 5.0, 48).view(2, 8, 3) ** 2  # data side, tau = 1
    w = torch.ones(2, 8)
    assert flow_matching_loss(x1 - x0, x0, x1, w).item() == 0.0
    assert torch.equal(flow_matching_loss(x1 - x0, x0, x1, w, per_sample=True), torch.zeros(2))
    reversed_target = flow_matching_loss(x0 - x1, x0, x1, w).item()
    assert reversed_target > 0
    assert math.isclose(reversed_target, (2 * (x1 - x0)).pow(2).mean().item(), rel_tol=1e-6)
    # The zero-loss velocity is the path's own: psi_tau moves by (x1 - x0) dtau, one Euler step lands on the
    # data.
    tau, dtau = torch.full((2,), 0.3), 1e-2
    step = (interpolate(x0, x1, tau + dtau) - interpolate(x0, x1, tau)) / dtau
    torch.testing.assert_close(step, x1 - x0, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(euler_integrate(lambda x, t: x1 - x0, x0, 1), x1)


def test_one_euler_step_is_x0_plus_v_at_source():
    x0 = torch.randn(2, 16, 4)
    seen = []

    def v(x, tau):
        seen.append(tau.clone())
        return torch.sin(x) * 3 + 1

    out = euler_integrate(v, x0, 1)
    assert torch.equal(out, x0 + (torch.sin(x0) * 3 + 1))
    assert len(seen) == 1 and torch.equal(seen[0], torch.zeros(2))


def test_n_step_euler_matches_closed_form_on_linear_field():
    # dx/dtau = a x: Euler with n steps gives x0 (1 + a/n)^n exactly.
    a, x0 = 0.7, torch.randn(2, 16, 3, dtype=torch.float64)
    for n in (1, 4, 10):
        out = euler_integrate(lambda x, tau: a * x, x0, n)
        torch.testing.assert_close(out, x0 * (1 + a / n) ** n, rtol=1e-12, atol=1e-12)
    # dx/dtau = tau: Euler sums the left Riemann sum (n - 1) / (2 n).
    out = euler_integrate(
        lambda x, tau: tau.view(-1, 1, 1).expand_as(x), torch.zeros(1, 1, 1, dtype=torch.float64), 4
    )
    assert math.isclose(out.item(), 3 / 8)


def test_horizon_weights_and_pad_mask():
    w = horizon_weights(16, 4, 2.0, 1.0)
    assert w.tolist() == [2.0] * 4 + [1.0] * 12
    x0, x1 = torch.zeros(1, 16, 1), torch.zeros(1, 16, 1)
    v = torch.zeros(1, 16, 1)
    v[0, 0] = 1.0  # error 1 on a prefix step (weight 2)
    v[0, 10] = 1.0  # error 1 on a tail step (weight 1)
    assert math.isclose(flow_matching_loss(v, x0, x1, w[None]).item(), 3 / 20, rel_tol=1e-6)
    weights = w[None].clone()
    weights[0, 10:] = 0  # padded tail: its error must not count
    assert math.isclose(flow_matching_loss(v, x0, x1, weights).item(), 2 / 14, rel_tol=1e-6)
