"""The Gaussian low-pass of the action's coarse error: a linear, symmetric, normalised filter."""

import math

import numpy as np
import pytest
import torch

from pixelai.image_blur import GaussianBlur


def dense(blur, shape):
    """The filter as a matrix (P, P), column k the blurred k-th basis image."""
    p = math.prod(shape)
    return blur(torch.eye(p, dtype=torch.float64).reshape(p, *shape)).reshape(p, p).T


def test_a_point_becomes_the_sampled_gaussian():
    blur = GaussianBlur(1.5)
    image = torch.zeros(1, 1, 21, 25, dtype=torch.float64)
    image[0, 0, 10, 12] = 1.0
    out = blur(image)[0, 0]
    r = np.arange(-10, 11)[:, None] ** 2 + np.arange(-12, 13)[None] ** 2
    taps = np.exp(-0.5 * (np.arange(-blur.radius, blur.radius + 1) / 1.5) ** 2)
    expected = np.where((np.abs(np.arange(-10, 11))[:, None] <= blur.radius) & (np.abs(np.arange(-12, 13))[None] <= blur.radius),
                        np.exp(-0.5 * r / 1.5 ** 2), 0.0) / taps.sum() ** 2
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-15)
    assert float(out.sum()) == pytest.approx(1.0)


def test_the_filter_is_symmetric_and_keeps_a_flat_interior():
    blur = GaussianBlur(1.0)
    m = dense(blur, (9, 11))
    torch.testing.assert_close(m, m.T)
    flat = blur(torch.ones(2, 3, 9, 11, dtype=torch.float64))
    torch.testing.assert_close(flat[..., 3:-3, 3:-3], torch.ones(2, 3, 3, 5, dtype=torch.float64))
    assert float(flat[0, 0, 0, 0]) < 0.5  # zero padding: outside the frame counts as 0


def test_jacobian_blurs_every_column():
    blur = GaussianBlur(2.0)
    jac = torch.randn(3, 1 * 7 * 10, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    out = blur.jacobian(jac, (1, 7, 10))
    m = dense(blur, (1, 7, 10))
    torch.testing.assert_close(out, m @ jac)
    with pytest.raises(ValueError, match="rows"):
        blur.jacobian(jac, (1, 7, 11))


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), float("inf"), True, "2"])
def test_bad_sigma_raises(sigma):
    with pytest.raises(ValueError, match="sigma"):
        GaussianBlur(sigma)


def test_bad_image_shape_raises():
    with pytest.raises(ValueError, match="H, W"):
        GaussianBlur(1.0)(torch.zeros(5))
