"""Every registered forward model honours the ForwardModel contract."""

import pytest
import torch

from pixelai import IMAGE_SHAPE, available_forward_models, load_forward_model


@pytest.fixture(scope="module", params=available_forward_models())
def model(request):
    return load_forward_model(request.param).eval()


def _mu(b, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    mean = torch.tensor([0.54229, -0.003462, 0.13411, -0.70217])
    return (mean + 0.15 * torch.randn(b, 4, generator=g)).to(dtype)


def test_shape_and_range(model):
    out = model(_mu(3))
    assert out.shape == (3, 1, *IMAGE_SHAPE)
    assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1


def test_float64_input(model):
    out = model(_mu(2, torch.float64))
    assert out.shape == (2, 1, *IMAGE_SHAPE) and torch.isfinite(out).all()


def test_gradient_flows_to_mu(model):
    mu = _mu(2).requires_grad_(True)
    target = torch.full((2, 1, *IMAGE_SHAPE), 0.5)
    ((model(mu) - target) ** 2).sum().backward()
    assert mu.grad is not None and torch.isfinite(mu.grad).all() and mu.grad.abs().sum() > 0


def test_batch_independence(model):
    mu = _mu(4, seed=1)
    batch = model(mu)
    for i in range(4):
        assert torch.allclose(batch[i:i + 1], model(mu[i:i + 1]), atol=1e-5)


def test_deterministic_in_eval_mode(model):
    mu = _mu(3, seed=2)
    assert torch.equal(model(mu), model(mu))


def test_bad_mu(model):
    n = len(model.joint_names)
    with pytest.raises(ValueError, match="Expected"):
        model(torch.zeros(2, n + 1))
    with pytest.raises(ValueError, match="Expected"):
        model(torch.zeros(n))
    with pytest.raises(ValueError, match="finite"):
        model(torch.full((1, n), float("nan")))
