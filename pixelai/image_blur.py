"""A Gaussian low-pass filter for images and image Jacobians (the coarse errors of perception and action, extensions).

The filter B is a separable convolution with a sampled, normalised Gaussian and zero padding,
so it is linear and symmetric (B^T = B): descending the blurred error mean((B e)^2) with the
blurred Jacobian B J is descending e^T B^2 e, whose gradient J^T B (B e) one backward pass gives.
It runs as two matrix products with banded (H, H) and (W, W) matrices, one per axis.
"""

from __future__ import annotations

import math

import torch

from .number_checks import is_real


class GaussianBlur:
    """B: images (..., H, W) -> the same shape, each image convolved with a Gaussian of std
    `sigma` pixels (kernel radius ceil(3 sigma), zero padding: a pixel outside the frame counts as 0).
    """

    def __init__(self, sigma: float):
        if not is_real(sigma) or not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"Expected a blur std sigma > 0 (pixels); got {sigma!r}")
        self.sigma = float(sigma)
        self.radius = max(1, math.ceil(3 * self.sigma))
        taps = torch.arange(-self.radius, self.radius + 1, dtype=torch.float64)
        kernel = torch.exp(-0.5 * (taps / self.sigma) ** 2)
        self._kernel = kernel / kernel.sum()
        self._bands: dict = {}

    def band(self, size: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
        """The 1-D filter along an axis of `size` pixels as a symmetric banded (size, size) matrix."""
        key = (size, dtype, torch.device(device))
        if key not in self._bands:
            offset = torch.arange(size)[None] - torch.arange(size)[:, None]
            inside = offset.abs() <= self.radius
            band = torch.where(inside, self._kernel[(offset + self.radius).clamp(0, 2 * self.radius)], 0.0)
            self._bands[key] = band.to(dtype=dtype, device=device)
        return self._bands[key]

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim < 2:
            raise ValueError(f"Expected images of shape (..., H, W); got {tuple(images.shape)}")
        h, w = images.shape[-2:]
        flat = images.reshape(-1, h, w)
        out = self.band(h, images.dtype, images.device) @ flat @ self.band(w, images.dtype, images.device)
        return out.reshape(images.shape)

    def jacobian(self, jac: torch.Tensor, image_shape) -> torch.Tensor:
        """B J: jac (B, P, n), P = prod(image_shape) with image_shape (..., H, W) -> (B, P, n)."""
        b, p, n = jac.shape
        if len(image_shape) < 2 or math.prod(image_shape) != p:
            raise ValueError(f"Expected a Jacobian with prod({tuple(image_shape)}) rows; got {p}")
        h, w = image_shape[-2:]
        rows = self.band(h, jac.dtype, jac.device) @ jac.reshape(-1, h, w * n)  # along H, each column and channel
        cols = self.band(w, jac.dtype, jac.device) @ rows.reshape(-1, w, n)  # along W
        return cols.reshape(b, p, n)
