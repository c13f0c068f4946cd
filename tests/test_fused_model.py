"""FusedModel: forward models fused in the likelihood, pinned by known answers on toy models."""

import numpy as np
import pytest
import torch

from pixelai import ActiveInferenceAgent, FusedModel, InferenceParams, perceive, run_closed_loop
from pixelai.conv_decoder import SHIPPED_CHECKPOINTS
from pixelai.fused_model import load_fusion
from pixelai.image_blur import GaussianBlur

from .test_engine_agent import IntegratorWorld
from .toy_models import LinearModel, SmoothModel, central_differences

PARAMS = InferenceParams(sigma_v=1e-3, beta=100.0, k=0.1, dt=0.1)


def _sum_sq(e):
    return e.pow(2).flatten(1).sum(dim=1)


def test_the_free_energy_is_the_precision_weighted_sum_of_the_members():
    a, b = SmoothModel(seed=1), SmoothModel(seed=2)
    fused = FusedModel([a, b], precisions=[1.0, 0.3], blurs=[1.0, 0.0])
    mu = torch.tensor([[0.1, -0.2], [0.05, 0.2]], dtype=torch.float64)
    x = torch.rand(2, 1, 4, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    lik = fused.likelihood
    expected = _sum_sq(GaussianBlur(1.0)(x - a(mu))) + 0.3 * _sum_sq(x - b(mu))
    torch.testing.assert_close(_sum_sq(lik.observe(x) - lik(mu)), expected)
    torch.testing.assert_close(fused(mu), (a(mu) + 0.3 * b(mu)) / 1.3)


def test_the_likelihood_jacobian_matches_finite_differences():
    lik = FusedModel([SmoothModel(seed=1), SmoothModel(seed=2)], precisions=[1.0, 0.3], blurs=[1.0, 0.0]).likelihood
    mu = torch.tensor([[0.1, -0.2], [0.05, 0.2]], dtype=torch.float64)
    g, jac = lik.jacobian(mu)
    assert g.shape == (2, 40) and jac.shape == (2, 40, 2)
    torch.testing.assert_close(g, lik(mu).flatten(1))
    torch.testing.assert_close(jac, central_differences(lik, mu), atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("method", ["newton", "gradient"])
def test_perception_settles_at_the_weighted_least_squares_pose(method):
    """Two linear models that disagree about the image: the fused belief is the closed-form
    minimiser of 1 * ||x - A1 mu - b||^2 + 0.25 * ||x - A2 mu - b||^2, away from either's own."""
    a, b = LinearModel(seed=0), LinearModel(seed=1)
    fused = FusedModel([a, b], precisions=[1.0, 0.25], blurs=[0.0, 0.0])
    x = a(torch.tensor([[0.1, -0.05]], dtype=torch.float64))
    r = (x.flatten(1) - a.b)[0]
    h = a.A.T @ a.A + 0.25 * b.A.T @ b.A
    expected = torch.linalg.solve(h, a.A.T @ r + 0.25 * b.A.T @ r)
    res = perceive(fused, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 2000, method=method,
                   early_exit=True, tol=1e-10)
    torch.testing.assert_close(res.mu[0], expected, atol=1e-6, rtol=0)
    assert (res.mu[0] - torch.tensor([0.1, -0.05], dtype=torch.float64)).abs().max() > 1e-3


def test_adapted_precisions_are_those_of_the_members_errors_at_the_first_fixed_point():
    """adapt_precisions: settled at the weighted least-squares pose mu1 of the given precisions,
    perception weighs each member by 1 / its mean squared error there and settles at that
    weighting's least-squares pose (closed forms for two linear members)."""
    a, b = LinearModel(seed=0), LinearModel(seed=1)
    x = a(torch.tensor([[0.1, -0.05]], dtype=torch.float64))
    r = (x.flatten(1) - a.b)[0]

    def least_squares(w):
        return torch.linalg.solve(w[0] * a.A.T @ a.A + w[1] * b.A.T @ b.A, w[0] * a.A.T @ r + w[1] * b.A.T @ r)

    mu1 = least_squares([1.0, 0.25])
    mse = [(r - m.A @ mu1).pow(2).mean() for m in (a, b)]
    expected = least_squares([1 / mse[0], 1 / mse[1]])
    fused = FusedModel([a, b], precisions=[1.0, 0.25], blurs=[0.0, 0.0], adapt_precisions=True)
    res = perceive(fused, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 2000, method="newton",
                   early_exit=True, tol=1e-10)
    assert (expected - mu1).abs().max() > 1e-3
    torch.testing.assert_close(res.mu[0], expected, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="method='newton'"):
        perceive(fused, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 10, method="gradient")
    with pytest.raises(ValueError, match="adapt_precisions a bool"):
        FusedModel([a], precisions=[1.0], blurs=[0.0], adapt_precisions="yes")


@pytest.mark.parametrize("method", ["newton", "gradient"])
def test_a_fusion_of_one_member_is_that_member(method):
    """One member, precision 1: perception equals the member's own, its blur perceive's error_blur
    (Sigma_v held: the fusion's error, which its adaptation thresholds, is the blurred one)."""
    params = InferenceParams(sigma_v=0.1, beta=0.0, k=0.1, dt=0.1, error_threshold=None)
    model = SmoothModel(seed=3)
    truth = torch.tensor([[0.15, -0.1], [-0.05, 0.2]], dtype=torch.float64)
    x = model(truth)
    mu0 = torch.zeros(2, 2, dtype=torch.float64)
    for blur in (0.0, 1.0):
        fused = FusedModel([model], precisions=[1.0], blurs=[blur])
        own = perceive(model, x, mu0, params, 500, method=method, error_blur=blur)
        torch.testing.assert_close(own.mu, truth, atol=1e-3, rtol=0)
        torch.testing.assert_close(perceive(fused, x, mu0, params, 500, method=method).mu, own.mu)


@pytest.mark.parametrize("method", ["newton", "gradient"])
def test_the_agent_acts_through_the_fused_likelihood(method):
    """Active inference with a one-member fusion runs as with the member; with two members of the
    world's own image the arm still reaches its goal."""
    q0, goal = np.array([0.2, 0.1]), np.array([0.4, 0.3])
    if method == "newton":
        params = InferenceParams(sigma_v=0.05, beta=2.0, k=1e-3, dt=0.05, action_damping=2.0, min_command=0.0)
    else:
        params = PARAMS

    def run(model, steps=600):
        agent = ActiveInferenceAgent(model, params, method=method)
        return run_closed_loop(agent, [IntegratorWorld(LinearModel())], q0, goal, steps,
                               mu0=torch.as_tensor(q0[None]))

    alone = run(LinearModel())
    np.testing.assert_allclose(run(FusedModel([LinearModel()], precisions=[1.0], blurs=[0.0])).q, alone.q)
    both = run(FusedModel([LinearModel(), LinearModel()], precisions=[1.0, 0.5], blurs=[0.0, 1.0]), steps=1500)
    np.testing.assert_allclose(both.q[-1, 0], goal, atol=2e-3)


def test_bad_members_and_settings_are_refused():
    with pytest.raises(ValueError, match="Expected one or more pixelai.ForwardModel"):
        FusedModel([torch.nn.Linear(2, 2)], precisions=[1.0], blurs=[0.0])
    with pytest.raises(ValueError, match="one joint_names and image_shape"):
        FusedModel([LinearModel(), LinearModel(joints=("LShoulderPitch", "LElbowYaw"))], precisions=[1, 1], blurs=[0, 0])
    with pytest.raises(ValueError, match="one joint_names and image_shape"):
        FusedModel([LinearModel(), LinearModel(image_shape=(4, 3))], precisions=[1, 1], blurs=[0, 0])
    with pytest.raises(ValueError, match="one value per member"):
        FusedModel([LinearModel(), LinearModel()], precisions=[1.0], blurs=[0, 0])
    with pytest.raises(ValueError, match="precisions > 0"):
        FusedModel([LinearModel()], precisions=[float("nan")], blurs=[0])
    with pytest.raises(ValueError, match="blurs >= 0"):
        FusedModel([LinearModel()], precisions=[1.0], blurs=[-1])
    with pytest.raises(ValueError, match="numbers"):
        FusedModel([LinearModel()], precisions="one", blurs=[0])
    with pytest.raises(ValueError, match="other than 'fusion'"):
        load_fusion(members="decoder,fusion")
    with pytest.raises(ValueError, match="MEMBER.KEY"):
        load_fusion(**{"silhoutte.width": "2"})
    with pytest.raises(ValueError, match="MEMBER.KEY"):
        load_fusion(**{"2.width": "2"})  # a position past the members
    with pytest.raises(ValueError, match="names 2 members, so give its position"):
        load_fusion(members="decoder,decoder", **{"decoder.width": "2"})
    with pytest.raises(ValueError, match="one value per member"):
        load_fusion(precisions="1,0.1,3")
    with pytest.raises(ValueError, match="adapt_precisions on or off"):
        load_fusion(adapt_precisions="sometimes")


def test_the_registry_builds_it_from_command_line_strings():
    fused = load_fusion(members="decoder,silhouette", precisions="1,0.1", blurs="2,0.5", adapt_precisions="off")
    assert [type(m).__name__ for m in fused.members] == ["ConvDecoder", "SilhouetteModel"]
    assert fused.likelihood.precisions == (1.0, 0.1) and fused.likelihood.blurs == (2.0, 0.5)
    assert not fused.likelihood.adapt_precisions
    assert (fused.members[0].width, fused.members[0].fourier_bands) == (2, 0)  # the wider one of stage w5
    narrow = load_fusion(**{"decoder.path": str(SHIPPED_CHECKPOINTS[1])})
    assert narrow.members[0].width == 1 and narrow.likelihood.precisions == (1.0, 0.1)
    assert narrow.likelihood.adapt_precisions
    two = load_fusion(members="decoder,decoder", **{"1.width": "2"})  # members of one name, by position
    assert [m.width for m in two.members] == [1, 2]
