"""The Cauchy pixel likelihood (pixelai.robust_likelihood) and perceive's robust_scale."""

import math

import pytest
import torch

from pixelai import InferenceParams, perceive
from pixelai.multi_start import visual_error
from pixelai.robust_likelihood import cauchy_cost, cauchy_weights, check_robust_scale

from .toy_models import LinearModel

PARAMS = InferenceParams(sigma_v=1e-2, dt=0.1, k=1.0)


def test_cost_is_the_gaussian_for_small_errors_and_its_gradient_is_the_weighted_error():
    e = torch.tensor([[1e-4, -2e-4, 3e-4]], dtype=torch.float64)
    assert cauchy_cost(e, 0.1).item() == pytest.approx((e ** 2 / 2).mean().item(), rel=1e-6)
    e = torch.tensor([[0.02, -0.3, 0.9, 0.0]], dtype=torch.float64, requires_grad=True)
    cost = cauchy_cost(e, 0.1)
    (grad,) = torch.autograd.grad(cost.sum(), e)
    expected = cauchy_weights(e.detach(), 0.1) * e.detach() / e.numel()
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=0)
    # by finite differences as well
    h = 1e-6
    for i in range(e.numel()):
        step = torch.zeros_like(e.detach())
        step[0, i] = h
        fd = (cauchy_cost(e.detach() + step, 0.1) - cauchy_cost(e.detach() - step, 0.1)).item() / (2 * h)
        assert fd == pytest.approx(grad[0, i].item(), rel=1e-6, abs=1e-12)
    w = cauchy_weights(torch.tensor([0.0, 0.1, 1.0]), 0.1)
    torch.testing.assert_close(w, torch.tensor([1.0, 0.5, 1 / 101]))


@pytest.mark.parametrize("bad", [0, -0.1, 1e-20, math.nan, math.inf, True, "0.1"])
def test_bad_scales_are_refused(bad):
    with pytest.raises(ValueError, match="Expected robust_scale >= 0.0001"):
        check_robust_scale(bad)
    model = LinearModel()
    x = model(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="Expected robust_scale >= 0.0001"):
        perceive(model, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 5, method="newton", robust_scale=bad)


def test_only_with_the_newton_update():
    model = LinearModel()
    x = model(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="Expected method='newton' with robust_scale"):
        perceive(model, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 5, robust_scale=0.1)


def _outlier_view(model, truth, pixels=2, value=0.45):
    """The model's image at truth with `pixels` pixels it cannot draw (each raised by `value`)."""
    x = model(truth).clone()
    x.view(len(truth), -1)[:, :pixels] += value
    return x


def test_pixels_the_model_cannot_draw_do_not_pull_the_belief():
    model = LinearModel(image_shape=(6, 8), seed=4)
    truth = torch.tensor([[0.1, -0.15]], dtype=torch.float64)
    x = _outlier_view(model, truth)
    mu0 = truth + torch.tensor([[0.08, -0.06]], dtype=torch.float64)
    gauss = perceive(model, x, mu0, PARAMS, 200, method="newton", early_exit=True, clamp_to_limits=False)
    robust = perceive(model, x, mu0, PARAMS, 200, method="newton", early_exit=True, clamp_to_limits=False,
                      robust_scale=0.05)
    gauss_err = (gauss.mu - truth).abs().max().item()
    robust_err = (robust.mu - truth).abs().max().item()
    assert gauss_err > 0.1  # the Gaussian's least squares fit covers the outliers with the wrong pose
    assert robust_err < gauss_err / 20
    # the robust belief is a stationary point of the Cauchy free energy (finite differences)
    h = 1e-6
    for j in range(2):
        step = torch.zeros_like(robust.mu)
        step[0, j] = h
        up = cauchy_cost(x - model(robust.mu + step), 0.05)
        down = cauchy_cost(x - model(robust.mu - step), 0.05)
        scale = cauchy_cost(x - model(mu0), 0.05)
        assert abs((up - down).item() / (2 * h)) < 1e-4 * scale.item() / 0.1


def test_the_same_fixed_point_where_the_model_draws_the_view():
    model = LinearModel(image_shape=(6, 8), seed=4)
    truth = torch.tensor([[0.1, -0.15], [-0.2, 0.05]], dtype=torch.float64)
    x = model(truth)
    mu0 = truth + torch.tensor([[0.08, -0.06], [-0.05, 0.09]], dtype=torch.float64)
    robust = perceive(model, x, mu0, PARAMS, 200, method="newton", early_exit=True, clamp_to_limits=False,
                      robust_scale=0.05, error_blur=1.0)
    torch.testing.assert_close(robust.mu, truth, atol=1e-6, rtol=0)


def test_visual_error_scores_the_cauchy_cost():
    model = LinearModel(image_shape=(6, 8), seed=4)
    truth = torch.tensor([[0.1, -0.15]], dtype=torch.float64)
    x = _outlier_view(model, truth)
    got = visual_error(model, x, truth, robust_scale=0.05)
    torch.testing.assert_close(got, cauchy_cost(x - model(truth), 0.05))
    torch.testing.assert_close(visual_error(model, x, truth), ((x - model(truth)) ** 2).flatten(1).mean(dim=1))
