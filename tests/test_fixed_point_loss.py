"""The fixed-point shift is where perception settles, and its penalty trains a decoder."""

import json

import numpy as np
import pytest
import torch

from pixelai import InferenceParams, perceive
from pixelai.fixed_point_loss import fixed_point_penalty, fixed_point_shift
from pixelai.free_energy import jacobian_forward
from pixelai.training import TrainConfig, train

from .test_training import CFG, dataset  # noqa: F401  (the synthetic blob dataset fixture)
from .toy_models import LinearModel, SmoothModel

PARAMS = InferenceParams(sigma_v=1e-2, dt=0.1, k=1.0)


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_shift_is_the_linear_models_perception_fixed_point(blur):
    model = LinearModel()
    q = torch.tensor([[0.2, -0.1]], dtype=torch.float64)
    residual = 0.02 * torch.linspace(-1, 1, 12, dtype=torch.float64).reshape(1, 1, 3, 4) ** 2
    jac = jacobian_forward(model, q)[1]
    delta = fixed_point_shift(jac, residual, blur=blur, damping=0.0)
    assert delta.abs().max() > 1e-3  # the residual does move the minimum
    res = perceive(model, model(q) + residual, q, PARAMS, 60, clamp_to_limits=False, method="newton",
                   error_blur=blur)
    torch.testing.assert_close(res.mu - q, delta, rtol=0, atol=1e-8)


def test_shift_predicts_a_nonlinear_models_fixed_point_to_first_order():
    model = SmoothModel()
    q = torch.tensor([[0.1, 0.15]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(4)
    direction = torch.randn(1, 1, 4, 5, generator=gen, dtype=torch.float64)
    jac = jacobian_forward(model, q)[1]
    misfits = []
    for size in (1e-2, 2e-3):  # the misfit is second order: relative to the shift, it shrinks with the residual
        residual = size * direction
        res = perceive(model, model(q) + residual, q, PARAMS, 80, clamp_to_limits=False, method="newton")
        delta = fixed_point_shift(jac, residual, damping=0.0)
        misfits.append(float((res.mu - q - delta).norm() / delta.norm()))
    assert misfits[0] < 5e-3 and misfits[1] < misfits[0] / 3, misfits


def test_shift_checks_shapes_and_is_differentiable():
    jac = torch.randn(2, 12, 2, dtype=torch.float64)
    residual = torch.randn(2, 1, 3, 4, dtype=torch.float64, requires_grad=True)
    fixed_point_penalty(fixed_point_shift(jac, residual), 0.1).backward()
    assert residual.grad is not None and residual.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="Expected jac"):
        fixed_point_shift(jac, residual[:, :, :2])


def test_penalty_is_quadratic_below_its_scale_and_linear_above():
    small = torch.tensor([[1e-4, 0.0]], dtype=torch.float64)
    assert fixed_point_penalty(small, 0.1).item() == pytest.approx(0.5e-8, rel=1e-4)
    big = torch.tensor([[30.0, 40.0]], dtype=torch.float64)  # ||delta|| = 50
    assert fixed_point_penalty(big, 0.1).item() == pytest.approx(0.1 * 50 - 0.01, rel=1e-3)
    with pytest.raises(ValueError, match="scale > 0"):
        fixed_point_penalty(small, 0.0)


def test_training_with_the_penalty_records_it_and_selects_on_it(dataset, tmp_path):  # noqa: F811
    cfg = TrainConfig(**{**CFG, "max_steps": 20}, fixed_point_weight=0.5, fixed_point_batch=8, fixed_point_blur=1.0)
    summary = train(dataset, tmp_path, cfg, show_progress=False)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert len(hist["test_shift_deg"]) == len(hist["step"]) == 2 and len(hist["test_shift_deg"][0]) == 4
    objective = np.array(hist["test"]) < np.array(hist["test_objective"])  # the penalty adds to the MSE
    assert objective.all() and summary["best_test_objective"] == pytest.approx(min(hist["test_objective"]))
    best = torch.load(tmp_path / "best.pt", weights_only=True)["metadata"]
    assert best["test_objective"] == pytest.approx(summary["best_test_objective"])
    assert best["train_config"]["fixed_point_weight"] == 0.5


@pytest.mark.parametrize("bad", [dict(fixed_point_weight=-1.0), dict(fixed_point_scale_deg=0.0),
                                 dict(fixed_point_batch=0), dict(fixed_point_weight=0.1, fixed_point_batch=300)])
def test_bad_fixed_point_settings_are_refused(bad):
    with pytest.raises(ValueError, match="fixed_point"):
        TrainConfig(**bad)
