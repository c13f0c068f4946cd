"""A Gaussian low-pass filter for images and image Jacobians (the action's coarse error, an extension).

The filter B is a separable convolution with a sampled, normalised Gaussian and zero padding,
so it is linear and symmetric (B^T = B): descending the blurred error mean((B e)^2) with the
blurred Jacobian B J is descending e^T B^2 e, whose gradient J^T B (B e) one backward pass gives.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional


class GaussianBlur:
    """B: images (..., H, W) -> the same shape, each image convolved with a Gaussian of std
    `sigma` pixels (kernel radius ceil(3 sigma), zero padding: a pixel outside the frame counts as 0).
    """

    def __init__(self, sigma: float):
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"Expected a blur std sigma > 0 (pixels); got {sigma!r}")
        self.sigma = float(sigma)
        self.radius = max(1, math.ceil(3 * self.sigma))
        taps = torch.arange(-self.radius, self.radius + 1, dtype=torch.float64)
        kernel = torch.exp(-0.5 * (taps / self.sigma) ** 2)
        self._kernel = kernel / kernel.sum()

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim < 2:
            raise ValueError(f"Expected images of shape (..., H, W); got {tuple(images.shape)}")
        h, w = images.shape[-2:]
        k = self._kernel.to(images.dtype).to(images.device)
        flat = images.reshape(-1, 1, h, w)
        flat = functional.conv2d(flat, k.view(1, 1, 1, -1), padding=(0, self.radius))
        flat = functional.conv2d(flat, k.view(1, 1, -1, 1), padding=(self.radius, 0))
        return flat.reshape(images.shape)

    def jacobian(self, jac: torch.Tensor, image_shape) -> torch.Tensor:
        """B J: jac (B, P, n), P = prod(image_shape) with image_shape (..., H, W) -> (B, P, n)."""
        b, p, n = jac.shape
        if math.prod(image_shape) != p:
            raise ValueError(f"Expected a Jacobian with prod({tuple(image_shape)}) rows; got {p}")
        cols = jac.transpose(1, 2).reshape(b * n, *image_shape)
        return self(cols).reshape(b, n, p).transpose(1, 2)
