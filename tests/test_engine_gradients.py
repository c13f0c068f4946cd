"""Each term of the update against central finite differences of the free energy it comes from (float64)."""

import math

import pytest
import torch

from pixelai import ActiveInferenceAgent, InferenceParams, perceive
from pixelai.free_energy import (action_derivative, adapt_sigma_v, attractor_free_energy, attractor_term,
                                 belief_derivative, clip_action, euler_step, gate_command, mean_squared,
                                 perception_term, predict_with_graph, prediction_error, to_normalized,
                                 visual_free_energy)

from .toy_models import LinearModel, SmoothModel

JOINTS = ("LShoulderPitch", "LShoulderRoll", "LElbowYaw")


def central_difference(f, v: torch.Tensor, h: float = 1e-6) -> torch.Tensor:
    """d f(v).sum() / dv for v (B, n), one coordinate at a time; rows of f depend on their own row."""
    grad = torch.zeros_like(v)
    for j in range(v.shape[1]):
        step = torch.zeros_like(v)
        step[:, j] = h
        grad[:, j] = (f(v + step) - f(v - step)) / (2 * h)
    return grad


@pytest.fixture
def setup():
    model = SmoothModel(JOINTS, (5, 6), seed=0, hidden=10, w_scale=0.5)
    gen = torch.Generator().manual_seed(5)
    mu = (torch.rand(4, 3, generator=gen, dtype=torch.float64) - 0.5)
    with torch.no_grad():
        x = model(mu + 0.1 * torch.randn(4, 3, generator=gen, dtype=torch.float64))
        rho = model(mu - 0.2 * torch.randn(4, 3, generator=gen, dtype=torch.float64))
    return model, mu, x, rho


def test_perception_term_is_minus_the_gradient_of_the_visual_free_energy(setup):
    model, mu, x, _ = setup
    sigma_v = torch.tensor([0.5, 1.0, 2.0, 4.0], dtype=torch.float64)  # per trial
    leaf, g = predict_with_graph(model, mu)
    term = perception_term(g, leaf, prediction_error(x, g), sigma_v)
    fd = central_difference(lambda m: visual_free_energy(x, model(m), sigma_v), mu)
    torch.testing.assert_close(term, -fd, rtol=1e-7, atol=1e-9)


def test_attractor_term_is_minus_the_gradient_of_the_attractor_free_energy(setup):
    model, mu, _, rho = setup
    beta, sigma_mu = 0.3, 2.0
    leaf, g = predict_with_graph(model, mu)
    term = attractor_term(g, leaf, rho, beta, sigma_mu)
    fd = central_difference(lambda m: attractor_free_energy(rho, model(m), beta, sigma_mu), mu)
    torch.testing.assert_close(term, -fd, rtol=1e-7, atol=1e-9)


def test_both_terms_share_one_forward_pass(setup):
    model, mu, x, rho = setup
    model.calls = 0
    leaf, g = predict_with_graph(model, mu)
    e_v = prediction_error(x, g)
    first = perception_term(g, leaf, e_v, 1.0, retain_graph=True)
    attractor_term(g, leaf, rho, 0.3, 1.0)
    assert model.calls == 1
    leaf2, g2 = predict_with_graph(model, mu)
    torch.testing.assert_close(first, perception_term(g2, leaf2, e_v, 1.0))
    # the engine: one forward per step, with or without a goal
    model.calls = 0
    perceive(model, x, mu, InferenceParams(sigma_v=1.0), 7)
    assert model.calls == 7
    model.calls = 0
    agent = ActiveInferenceAgent(model, InferenceParams(sigma_v=1.0, beta=0.1))
    agent.reset(mu, goal=rho)
    for _ in range(3):
        agent.step(x)
    assert model.calls == 3


def test_action_derivative_is_minus_the_gradient_through_the_integrator():
    """Linear g: x(a) = g(q + a dt) exactly, so -dF_g/da = -dt A^T (x - g(mu)) / Sigma_v = a_dot."""
    model, dt, sigma_v = LinearModel(JOINTS, (5, 6), seed=1), 0.065, 0.7
    q = torch.tensor([[0.1, 0.2, -0.3], [0.0, 0.4, 0.1]], dtype=torch.float64)
    mu = q + torch.tensor([[0.05, -0.02, 0.1], [-0.1, 0.0, 0.03]], dtype=torch.float64)
    leaf, g = predict_with_graph(model, mu)
    a_dot = action_derivative(perception_term(g, leaf, prediction_error(model(q), g), sigma_v), dt)
    fd = central_difference(lambda a: visual_free_energy(model(q + a * dt), model(mu), sigma_v), torch.zeros_like(q))
    torch.testing.assert_close(a_dot, -fd, rtol=1e-7, atol=1e-10)


def test_action_derivative_uses_the_jacobian_at_the_belief(setup):
    """Nonlinear g: a_dot is -d/da of e_v^T g(mu + a dt) / Sigma_v (the paper's dx/da ~ dg/dmu dt)."""
    model, mu, x, _ = setup
    dt, sigma_v = 0.1, 3.0
    leaf, g = predict_with_graph(model, mu)
    e_v = prediction_error(x, g)
    a_dot = action_derivative(perception_term(g, leaf, e_v, sigma_v), dt)
    fd = central_difference(lambda a: (e_v * model(mu + a * dt)).flatten(1).sum(1) / sigma_v, torch.zeros_like(mu))
    torch.testing.assert_close(a_dot, -fd, rtol=1e-7, atol=1e-10)


def test_normalized_term_is_the_gradient_with_respect_to_the_normalised_input(setup):
    model, mu, x, _ = setup
    scale, low = torch.tensor([0.5, 1.2, 2.0], dtype=torch.float64), torch.tensor([-1.0, -0.3, -2.0], dtype=torch.float64)
    mu_n = (mu - low) * scale - 1  # the decoder's input
    leaf, g = predict_with_graph(model, mu)
    term = to_normalized(perception_term(g, leaf, prediction_error(x, g), 1.0), scale)
    fd = central_difference(lambda m: visual_free_energy(x, model((m + 1) / scale + low), 1.0), mu_n)
    torch.testing.assert_close(term, -fd, rtol=1e-7, atol=1e-9)


def test_update_arithmetic():
    p, a = torch.tensor([[1.0, -2.0]]), torch.tensor([[0.5, 0.5]])
    torch.testing.assert_close(belief_derivative(p, None, 0.1), 0.1 * p)
    torch.testing.assert_close(belief_derivative(p, a, 0.1), 0.1 * p + a)
    torch.testing.assert_close(action_derivative(p, 0.065), -0.065 * p)
    torch.testing.assert_close(euler_step(a, p, 0.1), a + 0.1 * p)
    e = torch.tensor([[[[0.1, -0.2], [0.3, 0.0]]]])
    torch.testing.assert_close(mean_squared(e), torch.tensor([0.035]))


def test_action_clip_and_minimum_command():
    dt, clip = 0.065, math.radians(2)
    a = torch.tensor([[10.0, -10.0, 0.1, -0.02, 0.0305, 0.031]])
    clipped = clip_action(a, clip, dt)
    assert clipped.abs().max() * dt == pytest.approx(clip)
    torch.testing.assert_close(clipped[0, 2:], a[0, 2:])
    sent = gate_command(clipped, dt, 0.002)  # |a dt| >= 0.002 rad <=> |a| >= 0.0308 rad/s
    torch.testing.assert_close(sent, torch.tensor([[clip / dt, -clip / dt, 0.1, 0.0, 0.0, 0.031]]))


def test_adapt_sigma_v_applies_gamma_once_per_trial():
    sigma, adapted = torch.tensor([2e3, 2e3]), torch.tensor([False, False])
    history = []
    for err in ([0.05, 0.005], [0.008, 0.001], [0.002, 0.02], [0.001, 0.0]):
        sigma, adapted = adapt_sigma_v(sigma, adapted, torch.tensor(err), 10.0, 0.01)
        history.append(sigma.tolist())
    assert history == [[2e3, 2e4], [2e4, 2e4], [2e4, 2e4], [2e4, 2e4]]
    assert adapted.all()
    same, never = adapt_sigma_v(sigma, torch.tensor([False, False]), torch.tensor([0.0, 0.0]), 10.0, None)
    assert same is sigma and not never.any()
